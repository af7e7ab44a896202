"""Feature-extraction speed on the tiny backbone: one-pass multi-tap capture with early exit vs the naive way.

    python benchmarks/extract.py [--frames 17 --height 128 --width 160 --repeats 3 --json out.json]

Cases (50 steps, shift 5, guidance off, one 17-frame 128x160 segment):
  (a) ours, single tap L15_s34: 34 full transformer calls + one call stopped after block 15
  (b) naive: the unmodified diffusers WanVACEPipeline (all 50 steps, output_type="latent", so no VAE decode)
      with a forward hook on the block that reads L15's residual
  (c) ours, the paper's 16-tap sweep (layers 8/15/22/29 x steps 15/25/34/45) in one pass
  (d) naive x16: one hooked pipeline run per tap
Each ratio is printed next to the theoretical one from transformer-block counts (30 base + 15 VACE blocks per
full call; a call stopped after block L runs L+1 base blocks and the VACE blocks feeding them), twice:
  - per segment (wall clock of the whole extraction). Besides the transformer both sides run the VAE on the
    control clip; the pipeline encodes both halves of the context every time, ours encodes the clip-independent
    inactive half once per clip shape, so on this tiny model (where the VAE is ~10% of a segment) ours beats
    the block-count theory;
  - inside the transformer (time spent in transformer calls only), which is what the block counts model.
Goals: (a) vs (b) within 10% of theory; the 16-tap sweep >= 10x faster than 16 naive passes.
The machines this runs on may be shared: best-of-N interleaved timings, and the load average is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import PIL.Image
import torch
from diffusers import WanVACEPipeline

from vidihand.backbone import Backbone, SamplerSettings, make_scheduler, tiny_prompt_embeds

SINGLE_TAP = "L15_s34"
SWEEP = [f"L{layer}_s{step}" for layer in (8, 15, 22, 29) for step in (15, 25, 34, 45)]


class TransformerClock:
    """Seconds spent inside transformer calls: hooks around the diffusers forward (naive) and a wrapper around
    ``Backbone.transformer_call`` (ours)."""

    def __init__(self, backbone):
        self.seconds, self._start = 0.0, None
        backbone.transformer.register_forward_pre_hook(lambda m, a: self._begin())
        backbone.transformer.register_forward_hook(lambda m, a, out: self._end())
        call = backbone.transformer_call

        def timed_call(*args, **kwargs):
            self._begin()
            try:
                return call(*args, **kwargs)
            finally:
                self._end()

        backbone.transformer_call = timed_call

    def _begin(self):
        self._start = time.perf_counter()

    def _end(self):
        self.seconds += time.perf_counter() - self._start


def naive_capture(backbone, frames, prompt, noise, layer: int, step: int) -> torch.Tensor:
    """Run the whole pipeline and grab the residual after block ``layer`` (+ its hint) at ``step`` with hooks.

    The post-hint residual is what the next block receives, so hook that block's input (the last block has no
    hint: hook its output). Returns [C, F, H, W].
    """
    transformer = backbone.transformer
    pipe = WanVACEPipeline(
        tokenizer=None, text_encoder=None, vae=backbone.vae, scheduler=make_scheduler(50, 5.0), transformer=transformer
    )
    pipe.set_progress_bar_config(disable=True)
    state = {"call": -1}
    store = {}

    def count_call(module, args, kwargs):
        state["call"] += 1
        _, _, f, h, w = kwargs["hidden_states"].shape
        state["grid"] = (f, h // 2, w // 2)

    def keep(tokens):
        if state["call"] == step:
            store["x"] = tokens[0].detach().transpose(0, 1).reshape(-1, *state["grid"]).clone()

    handles = [transformer.register_forward_pre_hook(count_call, with_kwargs=True)]
    if layer + 1 < len(transformer.blocks):
        handles.append(transformer.blocks[layer + 1].register_forward_pre_hook(lambda m, a: keep(a[0])))
    else:
        handles.append(transformer.blocks[layer].register_forward_hook(lambda m, a, out: keep(out)))
    try:
        num_frames, height, width = frames.shape[:3]
        pipe(
            video=[PIL.Image.fromarray(f) for f in frames],
            prompt_embeds=prompt,
            height=height,
            width=width,
            num_frames=num_frames,
            num_inference_steps=50,
            guidance_scale=1.0,
            latents=noise.clone(),
            output_type="latent",
        )
    finally:
        for handle in handles:
            handle.remove()
    return store["x"]


def best_interleaved(clock, fns, repeats: int):
    """Run the cases round-robin ``repeats`` times; keep each case's minimum wall and in-transformer seconds.

    Interleaving spreads bursts of outside load over all cases instead of one.
    """
    best = [[float("inf"), float("inf"), None] for _ in fns]
    for _ in range(repeats):
        for slot, fn in zip(best, fns):
            clock.seconds = 0.0
            start = time.perf_counter()
            result = fn()
            slot[0], slot[1], slot[2] = min(slot[0], time.perf_counter() - start), min(slot[1], clock.seconds), result
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=17)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats of (a) and (b); best kept")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="1 by default: on a shared, oversubscribed CPU, multi-threaded kernels stall at their barriers",
    )
    parser.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    backbone = Backbone.tiny(seed=0)
    frames = np.random.RandomState(0).randint(0, 256, (args.frames, args.height, args.width, 3), dtype=np.uint8)
    prompt = tiny_prompt_embeds(backbone.text_dim)
    segment = "bench/seq/000000"
    noise = backbone.initial_noise(segment, args.frames, args.height, args.width)
    sampler = SamplerSettings()

    def ours(taps):
        return backbone.extract_segment(frames, segment, prompt, taps, sampler=sampler)

    clock = TransformerClock(backbone)
    load_before = os.getloadavg()[0]
    ours([SINGLE_TAP])  # warm-up (also fills the inactive-latent cache, as in a real extraction run)
    (w_single, t_single, feats), (w_naive, t_naive, naive_feat) = best_interleaved(
        clock,
        [lambda: ours([SINGLE_TAP]), lambda: naive_capture(backbone, frames, prompt, noise, 15, 34)],
        args.repeats,
    )
    max_diff = float((feats[SINGLE_TAP] - naive_feat).abs().max())

    [(w_sweep, t_sweep, sweep)] = best_interleaved(clock, [lambda: ours(SWEEP)], 2)
    w_naive16 = t_naive16 = sweep_diff = 0.0
    for name in SWEEP:
        layer, step = (int(part[1:]) for part in name.split("_"))
        [(wall, inside, feat)] = best_interleaved(
            clock, [lambda: naive_capture(backbone, frames, prompt, noise, layer, step)], 1
        )
        w_naive16, t_naive16 = w_naive16 + wall, t_naive16 + inside
        sweep_diff = max(sweep_diff, float((sweep[name] - feat).abs().max()))
    load_after = os.getloadavg()[0]

    theory_single = backbone.pipeline_block_count(50) / backbone.pass_block_count([SINGLE_TAP], 50)
    theory_sweep = 16 * backbone.pipeline_block_count(50) / backbone.pass_block_count(SWEEP, 50)
    ratios = {
        "single": (w_naive / w_single, t_naive / t_single, theory_single),
        "sweep16": (w_naive16 / w_sweep, t_naive16 / t_sweep, theory_sweep),
    }
    rows = [
        ("(a) ours, L15_s34", w_single, t_single, None),
        ("(b) naive pipeline + hook, L15_s34", w_naive, t_naive, ratios["single"]),
        ("(c) ours, 16-tap sweep, one pass", w_sweep, t_sweep, None),
        ("(d) naive, 16 hooked pipeline runs", w_naive16, t_naive16, ratios["sweep16"]),
    ]
    print(
        f"tiny Wan2.1-VACE (30 blocks, VACE at 0,2..28, hidden {backbone.hidden_size}), "
        f"{args.frames} frames {args.height}x{args.width}, 50 steps, shift 5, {args.threads} threads; "
        f"best of {args.repeats} interleaved for (a)/(b); load average {load_before:.1f} -> {load_after:.1f}"
    )
    print(
        f"{'case':37s} {'s/segment':>9s} {'in-transf':>9s} | {'ratio':>6s} {'in-transf':>9s} {'theory':>6s} "
        f"{'off by':>7s} {'in-transf':>9s}"
    )
    for label, wall, inside, ratio in rows:
        tail = ""
        if ratio is not None:
            r_wall, r_inside, theory = ratio
            tail = (
                f" {r_wall:6.2f} {r_inside:9.2f} {theory:6.2f} {100 * (r_wall / theory - 1):+6.1f}% "
                f"{100 * (r_inside / theory - 1):+8.1f}%"
            )
        print(f"{label:37s} {wall:9.3f} {inside:9.3f} |{tail}")

    def within(ratio, theory):
        return abs(ratio / theory - 1) <= 0.10

    r_wall, r_inside, theory = ratios["single"]
    print(
        f"goal (a) vs (b) within 10% of theory: per segment {'met' if within(r_wall, theory) else 'NOT met'}, "
        f"in-transformer {'met' if within(r_inside, theory) else 'NOT met'}"
    )
    r_wall16 = ratios["sweep16"][0]
    print(
        f"goal 16-tap sweep >= 10x faster than 16 naive passes: {'met' if r_wall16 >= 10 else 'NOT met'} "
        f"({r_wall16:.1f}x per segment)"
    )
    print(f"max |ours - naive| activation difference: single {max_diff:.2e}, sweep {sweep_diff:.2e}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(
                {
                    "seconds": {"single": w_single, "naive_single": w_naive, "sweep16": w_sweep, "naive16": w_naive16},
                    "in_transformer_seconds": {
                        "single": t_single,
                        "naive_single": t_naive,
                        "sweep16": t_sweep,
                        "naive16": t_naive16,
                    },
                    "ratios": {
                        k: {"per_segment": v[0], "in_transformer": v[1], "theory": v[2]} for k, v in ratios.items()
                    },
                    "goals_met": {
                        "single_within_10pct_per_segment": within(r_wall, theory),
                        "single_within_10pct_in_transformer": within(r_inside, theory),
                        "sweep16_at_least_10x": r_wall16 >= 10,
                    },
                    "max_abs_diff": {"single": max_diff, "sweep16": sweep_diff},
                    "load_average": [load_before, load_after],
                },
                handle,
                indent=2,
            )


if __name__ == "__main__":
    main()
