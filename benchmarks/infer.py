"""`infer` in bounded memory: frames/s and peak resident memory against video length and resolution.

    python benchmarks/infer.py [--seconds 1 --lengths 1,2,4 --resolutions 480p,1080p,4K --json out.json]

For every resolution and length (multiples of `--seconds`, 30 fps H.264 made here with PyAV) one
fresh process runs the infer stage's two worker passes (`stages.infer:infer_chunk` for every chunk,
then `infer_item`: rows, overlay.mp4, summary; the code `stage=infer` runs on its actors) on the
demo's tiny backbone (seeded) with a random-init tiny decoder, and reports its peak resident
memory (VmHWM from /proc), the resident memory once the model is built (before any frame), frames
per second over both passes, and the decode share: the seconds spent decoding the source (the
chunk pass and the overlay's second decode) over the total. Memory should be flat in both length
and resolution, up to the frame buffers of one source frame and the overlay encoder.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
RESOLUTIONS = {"480p": (854, 480), "1080p": (1920, 1080), "4K": (3840, 2160)}
WINDOW, HEIGHT = 9, 64  # the model's segment length and frame height


def write_clip(path: Path, frames: int, width: int, height: int, fps: int = 30) -> None:
    """A smooth pattern drifting right as H.264 (x264 ultrafast: making the clip is not what is measured)."""
    import av

    y, x = np.mgrid[0:height, 0:width]
    base = 127 + 100 * np.sin(2 * np.pi * x / width)[..., None] * np.cos(2 * np.pi * y / height)[..., None]
    base = np.repeat(base.astype(np.uint8), 3, axis=-1)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.codec_context.options = {"preset": "ultrafast"}
        for i in range(frames):
            frame = av.VideoFrame.from_ndarray(np.roll(base, 6 * i * width // 854, axis=1), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def vm(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def one(clip: Path, out: Path, chunk_windows: int, steps: int) -> dict:
    """Both passes on `clip` in this process; what it measured."""
    import torch

    from cache_schema import layout
    from stages.infer import count_frames, infer_chunk, infer_item
    from vidihand.api import HandModel
    from vidihand.backbone import build_backbone, prompt_embeddings
    from vidihand.backbone.configs import TINY_BACKBONE, config_copy
    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.hands.mano import load_hand_models
    from vidihand.hands.synthetic import write_synthetic_mano
    from vidihand.inference import plan_chunks

    torch.set_num_threads(1)
    config = config_copy(TINY_BACKBONE)
    backbone = build_backbone(config)
    write_synthetic_mano(out / "mano", seed=0)
    models = load_hand_models(out / "mano")
    channels = backbone.transformer.config.num_attention_heads * backbone.transformer.config.attention_head_dim
    torch.manual_seed(0)
    decoder = HandDecoder(DecoderConfig.tiny(in_channels=channels), models).eval()
    sampler = {"num_steps": steps, "shift": 5.0, "guidance_scale": 1.0, "base_seed": 0, "conditioning_scale": 1.0}
    bundle = {
        "tap": f"L15_s{max(1, int(0.7 * steps))}",
        "sampler": sampler,
        "features_dtype": "float16",
        "segment": {"num_frames": WINDOW},
        "preprocess": {"height": HEIGHT, "pad_multiple": 16},
        "conventions": {},
    }
    model = HandModel(backbone, decoder, prompt_embeddings(config, backbone), bundle, models, torch.device("cpu"))
    model_rss = vm("VmRSS")
    looking = {"count": 0, "frames": [], "cell_height": 240, "recording": False}
    job = {"video": clip.stem, "path": str(clip), "source": None, "item_id": clip.stem, "root": str(out / "infer")}
    job |= {"intrinsics": None, "hfov_deg": None, "frames_fps": 30.0, "fps": None, "score_threshold": 0.5}
    job |= {"overlay": True, "keep_features": False, "looking": looking, "formats": ["parquet"]}
    planned = plan_chunks(count_frames(clip), WINDOW, chunk_windows)
    t0 = time.perf_counter()
    worker = {"model": model, "bundle": bundle, "bundle_sha256": "benchmark"}
    for start, stop in planned:
        infer_chunk(worker, dict(job, start=start, stop=stop))
    assembler = {"hand_models": models, "faces": model.faces, "bundle": bundle, "bundle_sha256": "benchmark"}
    infer_item(assembler, dict(job, chunks=[s for s, _ in planned]))
    wall = time.perf_counter() - t0
    summary = json.loads((layout.infer_video(out / "infer", clip.stem) / layout.INFER_SUMMARY).read_text())
    decode = summary["seconds"]["read"] + summary["seconds"]["overlay_decode"]
    return {
        "frames": summary["frames"],
        "chunks": summary["chunks"],
        "seconds": round(wall, 3),
        "frames_per_s": round(summary["frames"] / wall, 3),
        "decode_share": round(decode / wall, 3),
        "peak_rss_mib": round(vm("VmHWM") / 2**20, 1),
        "model_rss_mib": round(model_rss / 2**20, 1),
        "phases": summary["seconds"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=1.0, help="the 1x length")
    parser.add_argument("--lengths", default="1,2,4")
    parser.add_argument("--resolutions", default="480p,1080p,4K")
    parser.add_argument("--chunk-windows", type=int, default=32)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--one", nargs=2, type=Path, help=argparse.SUPPRESS)  # CLIP OUT: one run, in this process
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(*args.one, args.chunk_windows, args.steps)))
        return
    work = Path(tempfile.mkdtemp(prefix="bench-infer-"))
    rows = []
    for name in args.resolutions.split(","):
        width, height = RESOLUTIONS[name]
        for times in (int(x) for x in args.lengths.split(",")):
            clip = work / f"{name}_{times}x.mp4"
            write_clip(clip, int(round(30 * args.seconds * times)), width, height)
            cmd = [sys.executable, __file__, "--one", str(clip), str(work / clip.stem)]
            cmd += ["--chunk-windows", str(args.chunk_windows), "--steps", str(args.steps)]
            done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, check=True)
            row = {"resolution": name, "length": f"{times}x", **json.loads(done.stdout.strip().splitlines()[-1])}
            rows.append(row)
            print(
                f"{name:>5} {row['length']:>3} {row['frames']:4d} frames  {row['frames_per_s']:7.2f} frames/s  "
                f"peak {row['peak_rss_mib']:7.1f} MiB (model {row['model_rss_mib']:.1f})  "
                f"decode {row['decode_share']:.0%}",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    main()
