"""A seeded tiny model and the infer stage's worker functions run in this process, for the
streaming, chunk, frame-rate and API tests (no CLI, no Ray, no training).

    python tests/tiny_infer.py CLIP OUT [--chunk-windows N] [--no-overlay]

runs one video through `stages.infer.infer_chunk` (every chunk) and `infer_item`, then prints
the process's peak resident memory (VmHWM, /proc) and the frames done as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np

WINDOW = 5  # the model's segment length (4k + 1)
HEIGHT = 32  # the model's frame height
TAP = "L15_s2"


def tiny_model(folder: Path):
    """A `HandModel`: the demo's tiny backbone, a random-init (seeded) tiny decoder, a synthetic MANO pair."""
    import torch

    from vidihand.api import HandModel
    from vidihand.backbone import build_backbone, prompt_embeddings
    from vidihand.backbone.configs import TINY_BACKBONE, config_copy
    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.hands.mano import load_hand_models
    from vidihand.hands.synthetic import write_synthetic_mano

    torch.set_num_threads(1)
    config = config_copy(TINY_BACKBONE)
    backbone = build_backbone(config)
    prompt = prompt_embeddings(config, backbone)
    if not (folder / "mano").exists():
        write_synthetic_mano(folder / "mano", seed=0)
    models = load_hand_models(folder / "mano")
    channels = backbone.transformer.config.num_attention_heads * backbone.transformer.config.attention_head_dim
    torch.manual_seed(0)
    decoder = HandDecoder(DecoderConfig.tiny(in_channels=channels), models).eval()
    sampler = {"num_steps": 3, "shift": 5.0, "guidance_scale": 1.0, "base_seed": 0, "conditioning_scale": 1.0}
    bundle = {
        "tap": TAP,
        "sampler": sampler,
        "features_dtype": "float16",
        "segment": {"num_frames": WINDOW},
        "preprocess": {"height": HEIGHT, "pad_multiple": 16},
        "conventions": {},
    }
    return HandModel(backbone, decoder, prompt, bundle, models, torch.device("cpu"))


def payload(clip: Path, out: Path, **changes) -> dict:
    """What `InferStage.payloads` gives a worker, for `clip` into `out`."""
    looking = {"count": 0, "frames": [], "cell_height": 240, "recording": False}
    base = {"video": clip.stem, "path": str(clip), "source": None, "item_id": clip.stem, "root": str(out)}
    base |= {"intrinsics": None, "hfov_deg": None, "frames_fps": 30.0, "fps": None, "score_threshold": 0.5}
    base |= {"overlay": True, "keep_features": False, "looking": looking, "formats": ["parquet"]}
    return base | changes


def run_video(model, clip: Path, out: Path, chunk_windows: int = 32, only=None, **changes) -> list[int]:
    """Every chunk of `clip` (or those starting at `only`), then the assembly, as the stage's two
    passes run them on its actors; returns the chunks' first model frames."""
    from cache_schema import layout
    from stages.infer import count_frames, infer_chunk, infer_item
    from vidihand.inference import plan_chunks

    job = payload(clip, out, **changes)
    planned = plan_chunks(count_frames(clip), WINDOW, chunk_windows)
    worker = {"model": model, "bundle": model.bundle, "bundle_sha256": "tiny"}
    for start, stop in planned:
        if (only is None or start in only) and not layout.infer_chunk(out, clip.stem, start).exists():
            infer_chunk(worker, dict(job, start=start, stop=stop))
    assembler = {"hand_models": model.hand_models, "faces": model.faces}
    assembler |= {"bundle": model.bundle, "bundle_sha256": "tiny"}
    infer_item(assembler, dict(job, chunks=[start for start, _ in planned]))
    return [start for start, _ in planned]


def write_clip(path: Path, frames: int, width: int, height: int, fps: float = 30.0, times=None) -> None:
    """H.264 (x264 ultrafast) of a smooth pattern drifting right, at `fps` or at `times` (s, on a 1/90000 s grid)."""
    import av

    y, x = np.mgrid[0:height, 0:width]
    base = 127 + 100 * np.sin(2 * np.pi * x / width)[..., None] * np.cos(2 * np.pi * y / height)[..., None]
    base = np.repeat(base.astype(np.uint8), 3, axis=-1)
    tb = Fraction(1, 90000)
    times = np.arange(frames) / fps if times is None else np.asarray(times)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.time_base, stream.codec_context.time_base = tb, tb
        stream.codec_context.options = {"preset": "ultrafast", "crf": "23"}
        for i, t in enumerate(times):
            frame = av.VideoFrame.from_ndarray(np.roll(base, 4 * i * width // 640, axis=1), format="rgb24")
            frame.pts, frame.time_base = int(round(t / tb)), tb
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def peak_rss_bytes() -> int:
    """This process's peak resident memory (VmHWM in /proc/self/status)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("clip", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--chunk-windows", type=int, default=32)
    parser.add_argument("--no-overlay", action="store_true")
    args = parser.parse_args()
    model = tiny_model(args.out.parent)
    run_video(model, args.clip, args.out, args.chunk_windows, overlay=not args.no_overlay)
    summary = json.loads((args.out / args.clip.stem / "summary.json").read_text())
    print(json.dumps({"peak_rss": peak_rss_bytes(), "frames": summary["frames"], "seconds": summary["seconds"]}))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    main()
