"""The real-size numbers on one GPU, in one run of a few minutes, printed as one JSON object.

    python benchmarks/gpu_check.py                 # CUDA: Wan2.1-VACE-1.3B (random weights), bf16, 81x480x672
    python benchmarks/gpu_check.py --tiny          # the same code on the tiny configs, on the CPU (a dry run)
    python benchmarks/gpu_check.py --output gpu.json

Without a CUDA device (and without --tiny) it prints a skip notice, as benchmarks/extract_gpu.py
does (`make bench` runs every benchmark on CPU machines too). Sections, each timed with the device
drained before and after (`torch.cuda.synchronize`) and with its own peak of
`torch.cuda.max_memory_allocated`; a section that raises is reported with its error and the others
still run, so one CUDA-only fault does not lose the rest:

  extraction        one segment at L15_s34: VACE context (VAE encode) + 34 full bf16 calls + one
                    call stopped after block 15 (Backbone.extract_segment); frames/s
  multi_tap         L8/L15/L22/L29 at s34 in one pass, and its overhead over the one-tap pass
  pipeline_hook     the unmodified diffusers WanVACEPipeline (50 steps, output_type="latent") with
                    forward hooks on the same four blocks: what the one pass replaces
  finetune_step     one VACE-branch step as stage=finetune takes it: float32 master weights, bf16
                    autocast, gradient checkpointing, AdamW, batch 1 (after one warm-up step)
  decoder_step      one decoder=paper step at batch 16 on random [1536, 21, 30, 42] features
  infer             `stages.infer:infer_item` (the worker of stage=infer) on an 81-frame 672x480
                    video with that backbone and the paper decoder: frames/s, and its ratio to the
                    extraction-only throughput

Random weights cost what the real ones do (the work does not depend on the values); the features
mean nothing. The prompt embedding is a random stand-in of the umT5 layout [1, 512, 4096].
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from extract_gpu import build, synchronize, timed  # noqa: E402

FOUR_TAPS = ("L8_s34", "L15_s34", "L22_s34", "L29_s34")
TAP = "L15_s34"


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def peak_gib(device: torch.device) -> float | None:
    return round(torch.cuda.max_memory_allocated(device) / 2**30, 2) if device.type == "cuda" else None


def section(report: dict, name: str, device: torch.device, fn) -> None:
    """Run one section; its result (or its error) goes to report[name] with its peak memory."""
    reset_peak(device)
    started = time.perf_counter()
    try:
        result = fn()
    except Exception as error:  # noqa: BLE001  (a report of every section beats a traceback of the first)
        result = {"error": f"{type(error).__name__}: {error}", "traceback": traceback.format_exc()[-3000:]}
    synchronize(device)
    result["peak_memory_gib"] = peak_gib(device)
    result["section_seconds"] = round(time.perf_counter() - started, 2)
    report[name] = result
    print(f"[gpu_check] {name}: {json.dumps({k: v for k, v in result.items() if k != 'traceback'})}", file=sys.stderr)


def random_frames(num_frames: int, height: int, width: int, seed: int) -> np.ndarray:
    return np.random.RandomState(seed).randint(0, 256, (num_frames, height, width, 3), dtype=np.uint8)


# ----------------------------------------------------------------------------------------------- sections


def extraction(backbone, frames, prompt, sampler, taps) -> dict:
    timings: dict[str, float] = {}
    seconds, features = timed(
        backbone.device,
        lambda: backbone.extract_segment(
            frames, "gpu_check/seq/000000", prompt, list(taps), sampler=sampler, timings=timings
        ),
    )
    feature = features[taps[0]]
    return {
        "taps": list(taps),
        "seconds": round(seconds, 3),
        "frames_per_second": round(frames.shape[0] / seconds, 3),
        "vace_context_seconds": round(timings["vace_context"], 3),
        "sampling_seconds": round(timings["sampling"], 3),
        "transformer_blocks": backbone.pass_block_count(list(taps), sampler.num_steps),
        "feature_shape": list(feature.shape),
        "finite": all(bool(torch.isfinite(f).all()) for f in features.values()),
    }


def pipeline_hook(backbone, frames, prompt, sampler, taps) -> dict:
    """diffusers' own pipeline, unmodified, with a forward hook per tapped block (block outputs at the
    tap's step; the VACE hint diffusers adds after a block is outside the hook, at no cost difference)."""
    from diffusers import WanVACEPipeline
    from PIL import Image

    from vidihand.backbone import Tap, make_scheduler

    parsed = [Tap.parse(t) for t in taps]
    pipeline = WanVACEPipeline(
        tokenizer=None,
        text_encoder=None,
        vae=backbone.vae,
        scheduler=make_scheduler(sampler.num_steps, sampler.shift, device=backbone.device),
        transformer=backbone.transformer,
    )
    pipeline.set_progress_bar_config(disable=True)
    state = {"step": 0}
    captured: dict[str, torch.Tensor] = {}

    def hook_for(tap):
        def hook(_module, _inputs, output):
            if state["step"] == tap.step:
                captured[tap.name] = output.detach().clone()

        return hook

    handles = [backbone.transformer.blocks[t.layer].register_forward_hook(hook_for(t)) for t in parsed]

    def count_step(_pipe, step, _timestep, callback_kwargs):
        state["step"] = step + 1
        return callback_kwargs

    video = [Image.fromarray(f) for f in frames]
    num_frames, height, width = frames.shape[:3]
    dtype = next(backbone.transformer.parameters()).dtype
    try:
        seconds, _ = timed(
            backbone.device,
            lambda: pipeline(
                video=video,
                prompt_embeds=prompt.to(backbone.device, dtype),
                height=height,
                width=width,
                num_frames=num_frames,
                num_inference_steps=sampler.num_steps,
                guidance_scale=1.0,
                generator=torch.Generator(device=backbone.device).manual_seed(0),
                output_type="latent",
                callback_on_step_end=count_step,
            ),
        )
    finally:
        for handle in handles:
            handle.remove()
    return {
        "taps": list(taps),
        "steps": sampler.num_steps,
        "seconds": round(seconds, 3),
        "frames_per_second": round(num_frames / seconds, 3),
        "captured": sorted(captured),
        "transformer_blocks": backbone.pipeline_block_count(sampler.num_steps),
    }


def finetune_step(device, tiny: bool, frames_shape, seed: int, precision: str) -> dict:
    """Float32 master weights (a fresh model: the extraction one is bf16 and frozen), bf16 autocast,
    checkpointing, AdamW on the VACE branch only, batch 1 at the segment's latent grid."""
    from vidihand.finetune.loop import trainable_vace_parameters
    from vidihand.finetune.objective import flow_matching_loss, loss_weights

    backbone = build(device, tiny, "fp32", seed)  # float32 weights, as the finetune stage loads them
    transformer = backbone.transformer
    params = trainable_vace_parameters(transformer)
    transformer.enable_gradient_checkpointing()
    transformer.train()
    optimizer = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.01)
    latent = backbone.latent_shape(*frames_shape)
    generator = torch.Generator(device="cpu").manual_seed(seed)
    x0 = torch.randn(latent, generator=generator).to(device)
    context = torch.randn((1, 96, *latent[2:]), generator=generator).to(device)
    text = torch.randn((1, 512, backbone.text_dim), generator=generator).to(device)
    sigmas = torch.tensor([0.5], device=device)
    noise = torch.randn(latent, generator=generator).to(device)
    weights = loss_weights(sigmas.cpu()).to(device)
    autocast = torch.bfloat16 if precision == "bf16" else None
    del backbone  # keep only the transformer (and drop the VAE)

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss = flow_matching_loss(transformer, x0, context, text, sigmas, noise, weights, autocast)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        return float(loss.detach())

    warm_seconds, _ = timed(device, step)
    seconds, loss = timed(device, step)
    result = {
        "seconds": round(seconds, 3),
        "warmup_seconds": round(warm_seconds, 3),
        "loss": loss,
        "trainable_parameters": sum(p.numel() for p in params),
        "latent_shape": list(latent),
        "precision": f"{'bf16 autocast' if autocast else 'float32'}, float32 master weights",
        "gradient_checkpointing": True,
    }
    return result  # the float32 copy, its gradients and AdamW state are freed with this frame


def decoder_step(device, tiny: bool, batch: int, grid: tuple[int, int, int], channels: int, work: Path) -> dict:
    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.decoder.losses import LossConfig, Targets, decoder_loss, training_solve_mask
    from vidihand.hands.mano import load_hand_models
    from vidihand.hands.synthetic import write_synthetic_mano

    models = {side: m.to(device) for side, m in load_hand_models(write_synthetic_mano(work / "mano")).items()}
    cfg = DecoderConfig.tiny(in_channels=channels) if tiny else DecoderConfig.paper(in_channels=channels)
    torch.manual_seed(0)
    model = HandDecoder(cfg, models).to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=0.01)
    frames_lat, h, w = grid
    num_frames = 4 * (frames_lat - 1) + 1
    g = torch.Generator().manual_seed(1)
    x = torch.randn(batch, channels, frames_lat, h, w, generator=g).to(device)
    k = torch.tensor([[16.0 * w, 16.0 * w, 8.0 * w, 8.0 * h]]).repeat(batch, 1).to(device)
    size = torch.tensor([[16 * w, 16 * h]]).repeat(batch, 1).to(device)
    joints = (torch.randn(batch, num_frames, 2, 21, 3, generator=g) * 0.03 + torch.tensor([0.0, 0.0, 0.4])).to(device)
    presence = torch.ones(batch, num_frames, 2, dtype=torch.bool, device=device)
    targets = Targets.from_joints(joints, presence, k, size, (16 * w, 16 * h))
    mask = training_solve_mask(targets, (h, w))
    loss_cfg = LossConfig()

    def step():
        optimizer.zero_grad(set_to_none=True)
        out = model(x, k, num_frames, solve_mask=mask, image_size=size)
        loss = decoder_loss(out, targets, k, loss_cfg).total
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        return float(loss.detach())

    timed(device, step)  # warm-up
    seconds = [timed(device, step)[0] for _ in range(3)]
    return {
        "preset": "tiny" if tiny else "paper",
        "parameters": sum(p.numel() for p in model.parameters()),
        "batch": batch,
        "features": [channels, *grid],
        "seconds": round(float(np.median(seconds)), 4),
        "seconds_all": [round(s, 4) for s in seconds],
    }


def write_video(path: Path, frames: np.ndarray, fps: float = 30.0) -> None:
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=int(fps))
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())


def infer(backbone, prompt, sampler, frames, tiny: bool, work: Path) -> dict:
    from stages.infer import infer_item
    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.hands.mano import load_hand_models
    from vidihand.hands.synthetic import write_synthetic_mano

    models = load_hand_models(write_synthetic_mano(work / "mano_infer"))
    cfg = DecoderConfig.tiny(in_channels=backbone.hidden_size) if tiny else DecoderConfig.paper()
    torch.manual_seed(0)
    decoder = HandDecoder(cfg, models).to(backbone.device).eval()
    num_frames, height, width = frames.shape[:3]
    clip = work / "clip.mp4"
    write_video(clip, frames)
    bundle = {
        "tap": TAP,
        "sampler": sampler.to_dict(),
        "features_dtype": "float16",
        "segment": {"num_frames": num_frames},
        "preprocess": {"height": height, "pad_multiple": 16},
        "conventions": {},
    }
    context = {
        "backbone": backbone,
        "decoder": decoder,
        "device": backbone.device,
        "prompt": prompt,
        "bundle": bundle,
        "bundle_sha256": "gpu_check",
        "faces": {side: m.faces for side, m in models.items()},
    }
    payload = {
        "path": str(clip),
        "video": "clip",
        "root": str(work / "infer"),
        "item_id": "clip",
        "intrinsics": None,
        "hfov_deg": 70.0,
        "frames_fps": 30.0,
        "score_threshold": 0.5,
        "overlay": False,  # the overlay video is CPU drawing and encoding, not the model's throughput
        "keep_features": False,
        "looking": {"count": 0, "frames": [], "cell_height": 240, "recording": False},  # no panels either
    }
    seconds, _ = timed(backbone.device, lambda: infer_item(context, payload))
    summary = json.loads((work / "infer" / "clip" / "summary.json").read_text())
    return {
        "frames": num_frames,
        "seconds": round(seconds, 3),
        "frames_per_second": round(num_frames / seconds, 3),
        "phases_seconds": {k: round(v, 3) for k, v in summary["seconds"].items()},
        "overlay": False,
    }


# ----------------------------------------------------------------------------------------------- main


def environment(device: torch.device) -> dict:
    import diffusers

    info = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if device.type == "cuda" else None,
        "diffusers": diffusers.__version__,
        "date": time.strftime("%Y-%m-%d", time.gmtime()),
    }
    if device.type == "cuda":
        info["total_memory_gib"] = round(torch.cuda.get_device_properties(device).total_memory / 2**30, 1)
    return info


def main() -> None:
    parser = argparse.ArgumentParser(description="real-size Wan2.1-VACE-1.3B numbers on one GPU, as one JSON")
    parser.add_argument("--tiny", action="store_true", help="tiny configs, a small clip, on the CPU (dry run)")
    parser.add_argument("--device", default=None, help="default: cuda (tiny: cpu)")
    parser.add_argument(
        "--precision",
        default=None,
        choices=["bf16", "fp32"],
        help="default bf16 on CUDA, fp32 on the CPU (a CPU without AVX512-BF16 runs bf16 matmuls ~10x slower)",
    )
    parser.add_argument("--frames", type=int, default=None, help="default 81 (tiny: 17)")
    parser.add_argument("--height", type=int, default=None, help="default 480 (tiny: 64)")
    parser.add_argument("--width", type=int, default=None, help="default 672 (tiny: 80)")
    parser.add_argument("--decoder-batch", type=int, default=None, help="default 16 (tiny: 2)")
    parser.add_argument("--skip", nargs="*", default=[], help="sections to leave out")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (a shared CPU stalls on more)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args()

    device = torch.device(args.device or ("cpu" if args.tiny else "cuda"))
    if device.type == "cuda" and not torch.cuda.is_available():
        print(json.dumps({"skipped": "no CUDA device; run on a GPU machine, or --tiny for the CPU dry run"}))
        return
    torch.set_num_threads(args.threads)  # the CPU side: video decode, preprocessing, the dry run's compute
    from vidihand.backbone import SamplerSettings, tiny_prompt_embeds

    num_frames = args.frames or (17 if args.tiny else 81)
    height = args.height or (64 if args.tiny else 480)
    width = args.width or (80 if args.tiny else 672)
    batch = args.decoder_batch or (2 if args.tiny else 16)
    sampler = SamplerSettings(num_steps=50, shift=5.0)
    started = time.perf_counter()
    report = {
        "environment": environment(device),
        "config": "tiny" if args.tiny else "Wan2.1-VACE-1.3B (random weights)",
    }
    report["segment"] = {"frames": num_frames, "height": height, "width": width}

    precision = args.precision or ("bf16" if device.type == "cuda" else "fp32")
    report["precision"] = precision
    t_build, backbone = timed(device, lambda: build(device, args.tiny, precision, args.seed))
    report["build_seconds"] = round(t_build, 2)
    report["parameters"] = sum(p.numel() for p in backbone.transformer.parameters())
    frames = random_frames(num_frames, height, width, args.seed)
    prompt = tiny_prompt_embeds(backbone.text_dim, seed=args.seed)
    # Warm-up: one full call and one stopped call run every kernel shape of the real pass.
    t_warm, _ = timed(device, lambda: backbone.extract_segment(frames, "warmup", prompt, ["L29_s1"], sampler=sampler))
    report["warmup_seconds"] = round(t_warm, 2)

    # The decoder's input grid: the tap's [F_lat, H_pat, W_pat] (e.g. [21, 30, 42] for 81 x 480 x 672).
    _, _, latent_frames, latent_height, latent_width = backbone.latent_shape(num_frames, height, width)
    _, patch_h, patch_w = backbone.transformer.config.patch_size
    feature_grid = (latent_frames, latent_height // patch_h, latent_width // patch_w)
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        work = Path(tmp)
        todo = {
            "extraction": lambda: extraction(backbone, frames, prompt, sampler, (TAP,)),
            "multi_tap": lambda: extraction(backbone, frames, prompt, sampler, FOUR_TAPS),
            "pipeline_hook": lambda: pipeline_hook(backbone, frames, prompt, sampler, FOUR_TAPS),
            "infer": lambda: infer(backbone, prompt, sampler, frames, args.tiny, work),
            "decoder_step": lambda: decoder_step(device, args.tiny, batch, feature_grid, backbone.hidden_size, work),
            "finetune_step": lambda: finetune_step(
                device, args.tiny, (num_frames, height, width), args.seed, precision
            ),
        }
        for name, fn in todo.items():
            if name in args.skip:
                continue
            if name == "finetune_step":  # the float32 training copy: free the bf16 extraction model first
                backbone = None
                synchronize(device)
            section(report, name, device, fn)
            if args.output:  # what is done so far survives a run cut off by the machine's time limit
                args.output.write_text(json.dumps(report, indent=1) + "\n")

    one, four = report.get("extraction", {}), report.get("multi_tap", {})
    hooked, inferred = report.get("pipeline_hook", {}), report.get("infer", {})
    ratios = {}
    if "seconds" in one and "seconds" in four:
        ratios["multi_tap_overhead"] = round(four["seconds"] / one["seconds"] - 1, 4)
    if "seconds" in four and "seconds" in hooked:
        ratios["pipeline_hook_over_multi_tap"] = round(hooked["seconds"] / four["seconds"], 3)
    if "frames_per_second" in one and "frames_per_second" in inferred:
        ratios["infer_over_extraction_fps"] = round(inferred["frames_per_second"] / one["frames_per_second"], 3)
    report["ratios"] = ratios
    report["goals"] = {  # the goal figures, for the reader to hold the numbers against
        "extraction_frames_per_second": 3.5,
        "multi_tap_overhead_max": 0.10,
        "decoder_step_seconds_max": 0.5,
        "infer_over_extraction_fps_min": 0.9,
    }
    report["total_seconds"] = round(time.perf_counter() - started, 1)
    text = json.dumps(report, indent=1)
    print(text)
    if args.output:
        args.output.write_text(text + "\n")


if __name__ == "__main__":
    main()
