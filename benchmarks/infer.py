"""Inference speed on the tiny backbone (CPU): seconds per video frame by phase, and streaming vs the cache.

    python benchmarks/infer.py [--frames 100 --window 17 --height 128 --width 224 --steps 10 --json out.json]

Runs `stages.infer:infer_item` — the worker of `stage=infer`, so the same code path — on a
generated clip with a random-init tiny Wan2.1-VACE (seeded) and a random-init tiny decoder, and
reports its phases per frame: read (PyAV decode), preprocess, VACE context (VAE-encoding each
window's control video, timed inside the backbone), sampling to the tap (noise + denoising steps
with early exit), features_copy (the fp16 cast), decoder, assembly, overlay render (mesh + skeleton
drawing) and overlay encode (H.264 with PyAV). Then, on the same windows, the extract-then-predict
path: features written to a `FeatureCache` (float16, as `extract` writes them), read back and
decoded; the ratio is streaming / cached (everything from the preprocessed frames to the decoder's
outputs on both sides). `--repeats N` alternates the two paths N times and keeps each one's fastest
run (the machine is shared: the minimum is the least disturbed).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cache_schema import features as feat
from stages.infer import infer_item
from vidihand import inference as inf
from vidihand.backbone import build_backbone, prompt_embeddings
from vidihand.decoder import DecoderConfig, HandDecoder
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano
from vidihand.sources import preprocess as pre

TAP = "L15_s7"
PHASES = (
    "read",
    "preprocess",
    "vace_context",
    "sampling",
    "features_copy",
    "decoder",
    "assembly",
    "overlay_render",
    "overlay_encode",
)
STREAMED = ("vace_context", "sampling", "features_copy", "decoder")  # what the cached path also does


def write_clip(path: Path, frames: int, width: int, height: int, fps: float = 30.0) -> None:
    """A drifting smooth pattern as H.264 (what a phone writes), with PyAV."""
    import av

    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=int(fps))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for i in range(frames):
            phase = 2 * np.pi * (x + 3 * i) / width
            img = 127 + 100 * np.stack([np.sin(phase + c) * np.cos(2 * np.pi * y / height) for c in (0, 2, 4)], -1)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img.astype(np.uint8), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def extract_then_predict(backbone, decoder, prompt, clip: Path, args, bundle: dict, sampler: dict, cache_dir: Path):
    """The cached path on the same windows: extract -> FeatureCache (fp16) -> read -> decoder. (extract s, predict s)"""
    shutil.rmtree(cache_dir, ignore_errors=True)
    clip_frames = inf.read_input(clip).frames
    geo = pre.frame_geometry(args.width, args.height, args.height)
    frames = np.stack([pre.preprocess_frame(f, geo) for f in clip_frames])
    windows = inf.plan_windows(len(frames), args.window)
    k = pre.preprocess_intrinsics(inf.hfov_intrinsics(args.width, args.height, 70.0), geo)
    channels = backbone.transformer.config.num_attention_heads * backbone.transformer.config.attention_head_dim
    cache = feat.FeatureCache(cache_dir)
    grid = None
    t0 = time.perf_counter()
    for row, w in enumerate(windows):
        acts = backbone.extract_segment(
            inf.window_frames(frames, w), f"video/clip/{w.start:06d}", prompt, [bundle["tap"]], sampler=sampler
        )
        array = acts[bundle["tap"]].float().numpy().astype(np.float16)
        if grid is None:
            grid = feat.grid_name(*array.shape[1:])
            cache.create_arrays({grid: len(windows)}, [bundle["tap"]], channels, "float16", "none")
        cache.write(grid, bundle["tap"], row, array)
    extract_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    kt = torch.tensor([[k.fx, k.fy, k.cx, k.cy]], dtype=torch.float32)
    size = torch.tensor([[geo.width, geo.height]], dtype=torch.float32)
    for row, _ in enumerate(windows):
        x = torch.from_numpy(cache.read(grid, bundle["tap"], row).astype(np.float32))[None]
        with torch.no_grad():
            decoder(x, kt, args.window, image_size=size)
    return extract_s, time.perf_counter() - t0, len(windows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--window", type=int, default=17)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=224)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    work = Path(tempfile.mkdtemp(prefix="bench-infer-"))
    clip = work / "clip.mp4"
    write_clip(clip, args.frames, args.width, args.height)
    bb = {"source": "tiny", "seed": 0, "transformer": None, "vae": None, "precision": "fp32", "vace_checkpoint": None}
    bb["text"] = {"seed": 0, "num_tokens": 8}
    backbone = build_backbone(bb)
    prompt = prompt_embeddings(bb, backbone)
    write_synthetic_mano(work / "mano", seed=0)
    models = load_hand_models(work / "mano")
    channels = backbone.transformer.config.num_attention_heads * backbone.transformer.config.attention_head_dim
    torch.manual_seed(0)
    decoder = HandDecoder(DecoderConfig.tiny(in_channels=channels), models).eval()
    sampler = {"num_steps": args.steps, "shift": 5.0, "guidance_scale": 1.0, "base_seed": 0, "conditioning_scale": 1.0}
    bundle = {
        "tap": TAP if args.steps == 10 else f"L15_s{int(0.7 * args.steps)}",
        "sampler": sampler,
        "features_dtype": "float16",
        "segment": {"num_frames": args.window},
        "preprocess": {"height": args.height, "pad_multiple": 16},
        "conventions": {},
    }
    context = {
        "backbone": backbone,
        "decoder": decoder,
        "device": torch.device("cpu"),
        "prompt": prompt,
        "bundle": bundle,
        "bundle_sha256": "benchmark",
        "faces": {side: m.faces for side, m in models.items()},
    }
    payload = {
        "path": str(clip),
        "video": "clip",
        "root": str(work / "out"),
        "item_id": "clip",
        "intrinsics": None,
        "hfov_deg": 70.0,
        "frames_fps": 30.0,
        "score_threshold": 0.5,
        "overlay": True,
        "keep_features": False,
        "looking": {"count": 0, "frames": [], "cell_height": 240, "recording": False},  # panels are not timed here
    }
    streamed, cached_runs, extracts = [], [], []
    for _ in range(args.repeats):
        shutil.rmtree(work / "out", ignore_errors=True)
        started = time.perf_counter()
        infer_item(context, payload)
        total_s = time.perf_counter() - started
        phases_s = json.loads((work / "out" / "clip" / "summary.json").read_text())["seconds"]
        streamed.append((sum(phases_s[k] for k in STREAMED), total_s, phases_s))
        extract_s, predict_s, num_windows = extract_then_predict(
            backbone, decoder, prompt, clip, args, bundle, sampler, work / "cache"
        )
        cached_runs.append(extract_s + predict_s)
        extracts.append((extract_s, predict_s))
    streaming, total, phases = min(streamed, key=lambda r: r[0])
    cached = min(cached_runs)

    n = args.frames
    print(
        f"tiny backbone, CPU ({args.threads} thread(s)): {n} frames {args.width}x{args.height}, windows of "
        f"{args.window} ({num_windows} windows), {args.steps} steps, tap {bundle['tap']}, best of {args.repeats}"
    )
    print(f"| {'phase':<15} | {'s/frame':>10} | {'share':>7} |")
    print(f"|{'-' * 17}|{'-' * 12}|{'-' * 9}|")
    for name in PHASES:
        print(f"| {name:<15} | {phases[name] / n:>10.5f} | {phases[name] / total:>7.1%} |")
    print(f"| {'total':<15} | {total / n:>10.5f} | {n / total:>5.2f} frames/s |")
    print(
        f"streaming (context+sampling+copy+decoder) {streaming:.3f} s; extract->cache->predict {cached:.3f} s; "
        f"ratio streaming/cached = {streaming / cached:.3f} (each run: streaming "
        f"{[round(r[0], 3) for r in streamed]}, cached {[round(c, 3) for c in cached_runs]})"
    )
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "phases_s": phases,
                    "total_s": total,
                    "frames": n,
                    "windows": num_windows,
                    "streaming_s": streaming,
                    "cached_s": cached,
                    "runs": {"streaming_s": [r[0] for r in streamed], "extract_predict_s": extracts},
                },
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
