"""Real-size extraction check for a GPU machine: Wan2.1-VACE-1.3B architecture, random weights, bf16.

    python benchmarks/extract_gpu.py                      # cuda, 81 frames 480x672, tap L15_s34, prints JSON
                                                          # (without a CUDA device it prints a skip notice)
    python benchmarks/extract_gpu.py --tiny --device cpu  # the same logic on the tiny config (a CPU smoke test)

Builds WanVACETransformer3DModel with the 1.3B config (docs/wan_vace.md §1.1) and the real Wan2.1
VAE config, random weights (seeded, initialised directly on the device), and measures the seconds one
81-frame 480x672 segment takes through ``Backbone.extract_segment``: VACE context (VAE encode, float32) +
34 full bf16 transformer calls + one call stopped after block 15. Random weights give the real cost (the
work does not depend on the values), not meaningful features. The prompt embedding is a random stand-in of
the umT5 layout [1, 512, 4096] (no text encoder is built).

Needs torch with CUDA and diffusers 0.43 importable; this file adds the repository root to sys.path itself.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import numpy as np  # noqa: E402
import torch  # noqa: E402

try:
    import diffusers  # noqa: E402
    from diffusers import AutoencoderKLWan, WanVACETransformer3DModel  # noqa: E402
except ImportError as error:  # the GPU image may lack diffusers: say so instead of a bare traceback
    sys.exit(f"extract_gpu.py needs diffusers 0.43 (pip install diffusers==0.43.0): {error}")

from vidihand.backbone import (  # noqa: E402
    TINY_TRANSFORMER,
    TINY_VAE,
    WAN2_1_VACE_1_3B_TRANSFORMER,
    WAN2_1_VAE,
    Backbone,
    SamplerSettings,
    Tap,
    schedule_provenance,
    tiny_prompt_embeds,
)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(device, fn):
    """(seconds, result), with the device drained before and after so GPU work is counted."""
    synchronize(device)
    start = time.perf_counter()
    result = fn()
    synchronize(device)
    return time.perf_counter() - start, result


def build(device: torch.device, tiny: bool, precision: str, seed: int) -> Backbone:
    """Random-init models created directly on ``device`` (a 2.15 B-parameter CPU init would dominate the run)."""
    transformer_config = dict(TINY_TRANSFORMER if tiny else WAN2_1_VACE_1_3B_TRANSFORMER)
    vae_config = dict(TINY_VAE if tiny else WAN2_1_VAE)
    torch.manual_seed(seed)
    with device:
        transformer = WanVACETransformer3DModel(**transformer_config).eval()
        vae = AutoencoderKLWan(**vae_config).eval()
    return Backbone(
        transformer,
        vae,
        device=device,
        precision=precision,
        source={"source": "random-init", "seed": seed, "tiny": tiny},
    )


def main() -> None:
    parser = argparse.ArgumentParser(description="Wan2.1-VACE-1.3B extraction seconds per segment (random weights)")
    parser.add_argument("--tiny", action="store_true", help="tiny config and a small clip (CPU smoke test)")
    parser.add_argument("--device", default=None, help="default: cuda when available (else the run is skipped)")
    parser.add_argument("--precision", default="bf16", choices=["bf16", "fp32"])
    parser.add_argument("--frames", type=int, default=None, help="default 81 (tiny: 17)")
    parser.add_argument("--height", type=int, default=None, help="default 480 (tiny: 128)")
    parser.add_argument("--width", type=int, default=None, help="default 672 (tiny: 160)")
    parser.add_argument("--tap", default="L15_s34")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--shift", type=float, default=5.0)
    parser.add_argument("--repeats", type=int, default=2, help="timed segments after the warm-up")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", default=None, help="also write the JSON here")
    args = parser.parse_args()

    if args.device is None and not torch.cuda.is_available():
        # `make bench` runs every benchmark on CPU machines too: there this GPU check has nothing to measure.
        print(json.dumps({"skipped": "no CUDA device; run on a GPU machine, or --tiny --device cpu to smoke-test"}))
        return
    device = torch.device(args.device or "cuda")
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda but torch sees no CUDA device (use --tiny --device cpu for the CPU smoke test)")
    num_frames = args.frames or (17 if args.tiny else 81)
    height = args.height or (128 if args.tiny else 480)
    width = args.width or (160 if args.tiny else 672)
    tap = Tap.parse(args.tap)
    sampler = SamplerSettings(num_steps=args.steps, shift=args.shift)

    t_build, backbone = timed(device, lambda: build(device, args.tiny, args.precision, args.seed))
    frames = np.random.RandomState(args.seed).randint(0, 256, (num_frames, height, width, 3), dtype=np.uint8)
    prompt = tiny_prompt_embeds(backbone.text_dim, seed=args.seed)  # stand-in for umT5 [1, 512, text_dim]
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    # Warm-up: one full call and one stopped call run every kernel shape of the real pass (and fill the
    # inactive-latent cache for this clip size, as the first segment of a real run does).
    warm_tap = f"L{backbone.num_layers - 1}_s1"
    t_warm, _ = timed(device, lambda: backbone.extract_segment(frames, "warmup", prompt, [warm_tap], sampler=sampler))

    t_context, _ = timed(device, lambda: backbone.vace_context(frames))
    seconds, features = [], None
    for repeat in range(args.repeats):
        t, features = timed(
            device,
            lambda: backbone.extract_segment(frames, f"bench/seq/{repeat:06d}", prompt, [tap.name], sampler=sampler),
        )
        seconds.append(t)
    feature = features[tap.name]

    # One full transformer call, for the per-call cost and an estimate of the naive pipeline (50 calls).
    context = backbone.vace_context(frames)
    noise = backbone.initial_noise("bench/seq/000000", num_frames, height, width).to(device)
    timestep = torch.tensor([int(schedule_provenance(sampler)["timesteps"][tap.step])], device=device)
    with torch.no_grad():
        t_call, _ = timed(device, lambda: backbone.transformer_call(noise, timestep, prompt.to(device), context, None))

    blocks_ours = backbone.pass_block_count([tap.name], args.steps)
    blocks_naive = backbone.pipeline_block_count(args.steps)
    report = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__,
        "diffusers": diffusers.__version__,
        "config": "tiny" if args.tiny else "Wan2.1-VACE-1.3B (random weights)",
        "precision": args.precision,
        "parameters": sum(p.numel() for p in backbone.transformer.parameters()),
        "segment": {"frames": num_frames, "height": height, "width": width},
        "latent_shape": list(backbone.latent_shape(num_frames, height, width)),
        "tokens": int(np.prod(feature.shape[1:])),
        "tap": tap.name,
        "sampler": sampler.to_dict(),
        "seconds_per_segment": min(seconds),
        "seconds_per_segment_all": seconds,
        "seconds_per_segment_mean": statistics.fmean(seconds),
        "vae_context_seconds": t_context,
        "full_transformer_call_seconds": t_call,
        "naive_pipeline_estimate_seconds": args.steps * t_call + 2 * t_context,
        "blocks": {
            "ours": blocks_ours,
            "naive_pipeline": blocks_naive,
            "theoretical_ratio": blocks_naive / blocks_ours,
        },
        "build_seconds": t_build,
        "warmup_seconds": t_warm,
        "peak_memory_gib": (torch.cuda.max_memory_allocated(device) / 2**30) if device.type == "cuda" else None,
        "feature_shape": list(feature.shape),
        "feature_finite_fraction": float(torch.isfinite(feature).float().mean()),
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.output:
        Path(args.output).write_text(text + "\n")


if __name__ == "__main__":
    main()
