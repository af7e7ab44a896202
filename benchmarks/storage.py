"""Storage per segment, per artifact and per codec, with what a lossy codec costs downstream (issue #12).

    python benchmarks/storage.py [--segments 2] [--codecs lossless,jpeg:95,jpeg:90,jpeg:85,jpegxl:90]
                                 [--latent-frames 17] [--feature-frames 17] [--feature-crop 240x336] [--demo]

Generates real-size segments (480x672, 81 frames: the synthetic source's textured scenes with
two-hand MANO renders, occluders and lighting changes), stores them through the real stores
(`cache_schema.segments.SegmentStore`, `cache_schema.latents.LatentCache`) in a temporary folder
and prints one table:

- frames and each overlay target kind: bytes per segment on disk, encode and decode frames/s
  (one thread), PSNR against the lossless store (targets: against targets drawn on lossless
  frames, i.e. the end-to-end error of storing frames *and* targets with that codec);
- the relative L2 change ||z_codec - z_lossless|| / ||z_lossless|| of the VACE control latent and
  of the skeleton target latent (tiny VAE, `conf/backbone/tiny.yaml`), and of one tap of the tiny
  backbone's features (L15_s7 of 10 steps);
- latents per storage dtype (float32 / float16 / bfloat16, control + skeleton + mesh, bytes on
  disk) and features per tap (float16, computed for the real model: C = 1536).

The tiny models run on the CPU, so the latent error uses the first `--latent-frames` frames at full
resolution and the feature error a `--feature-crop` centre crop of the first `--feature-frames`
frames (the VAE and the DiT are local operators: the relative error of a crop estimates the whole).
`--demo` adds the demo clips (`make demo`: dataset=demo_video, 128 rows) as a second part.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cache_schema import codecs
from cache_schema import latents as lat
from cache_schema import segments as seg
from vidihand.hands.render import overlay_targets

REAL_CHANNELS = 1536  # Wan2.1-VACE-1.3B hidden size: the feature cache's C
KINDS = ("skeleton", "mesh")
SAMPLER = {"num_steps": 10, "shift": 5.0, "guidance_scale": 1.0, "base_seed": 0, "conditioning_scale": 1.0}
TAP = "L15_s7"


def parse_codec(text: str) -> dict:
    name, _, quality = text.partition(":")
    return codecs.normalize({"name": name, **({"quality": int(quality)} if quality else {})})


def label(spec: dict) -> str:
    return spec["name"] if codecs.is_lossless(spec) else f"{spec['name']} q{spec['quality']}"


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse))


def rel_l2(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm((a - b).ravel()) / max(np.linalg.norm(b.ravel()), 1e-12))


# --------------------------------------------------------------------------- inputs


def synthetic_segments(count: int, frames: int, width: int, height: int, work: Path):
    """[(frames [T, H, W, 3] uint8, hands for overlay_targets, K, faces)]: real-size synthetic segments."""
    from vidihand.hands.mano import load_hand_models
    from vidihand.hands.synthetic import write_synthetic_mano
    from vidihand.sources.synthetic import SyntheticSource

    write_synthetic_mano(work / "hand_model")
    faces = {side: m.faces for side, m in load_hand_models(work / "hand_model").items()}
    source = SyntheticSource(
        work / "hand_model", num_sequences=count, frames_per_sequence=frames, width=width, height=height, seed=12
    )
    out = []
    for info in source.sequences():
        clip = np.stack(list(source.read_frames(info, 0, frames)))
        hands = [(a.frame, a.side, a.joints3d, a.vertices) for a in source.read_hands(info)]
        k = source.intrinsics(info)
        out.append((clip, hands, (k.fx, k.fy, k.cx, k.cy), faces))
    return out


def demo_segments(work: Path, num_frames: int = 17, height: int = 128):
    """The demo clips (vidihand/sources/clips.py), decoded and preprocessed as dataset=demo_video does."""
    import cv2

    from vidihand.sources import preprocess as pre
    from vidihand.sources.clips import write_demo_clips

    out = []
    for path in write_demo_clips(work / "clips"):
        capture = cv2.VideoCapture(str(path))
        raw = []
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            raw.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        geo = pre.frame_geometry(raw[0].shape[1], raw[0].shape[0], height, 16)
        for start in range(0, len(raw) - num_frames + 1, num_frames):
            out.append(np.stack([pre.preprocess_frame(f, geo) for f in raw[start : start + num_frames]]))
    return out


# --------------------------------------------------------------------------- measurements


def store_round_trip(frames: np.ndarray, spec: dict, folder: Path) -> tuple[np.ndarray, int, float, float]:
    """(decoded frames, bytes on disk, encode frames/s, decode frames/s) through a real SegmentStore."""
    import zarr

    t, h, w = frames.shape[:3]
    grid = seg.grid_name(t, h, w)
    store = seg.SegmentStore(folder)
    store.create_arrays({grid: 1}, spec)
    array = zarr.open_array(folder / seg.FRAMES / grid, mode="r+")
    start = time.perf_counter()
    array[0] = frames
    encode = t / (time.perf_counter() - start)
    start = time.perf_counter()
    back = store.read_segment(grid, 0)
    decode = t / (time.perf_counter() - start)
    return back, folder_bytes(folder / seg.FRAMES / grid), encode, decode


class Models:
    def __init__(self):
        from vidihand.backbone import TINY_BACKBONE, build_backbone, prompt_embeddings
        from vidihand.backbone.vae import LatentEncoder, load_vae

        torch.set_num_threads(1)
        self.vae = LatentEncoder(load_vae(TINY_BACKBONE))
        self.backbone = build_backbone(TINY_BACKBONE)
        self.prompt = prompt_embeddings(TINY_BACKBONE, self.backbone)

    def latent(self, frames: np.ndarray) -> np.ndarray:
        return self.vae.latents(frames)

    def feature(self, frames: np.ndarray) -> np.ndarray:
        out = self.backbone.extract_segment(frames, "bench/seq/000000", self.prompt, [TAP], sampler=SAMPLER)
        return out[TAP].float().numpy()


def crop(frames: np.ndarray, count: int, size: tuple[int, int] | None) -> np.ndarray:
    clip = frames[: min(count, len(frames))]
    if size is None:
        return clip
    h, w = min(size[0], clip.shape[1]), min(size[1], clip.shape[2])
    top, left = (clip.shape[1] - h) // 2 // 16 * 16, (clip.shape[2] - w) // 2 // 16 * 16
    return np.ascontiguousarray(clip[:, top : top + h, left : left + w])


def measure_part(name, segments, specs, models, args, work: Path, with_targets: bool) -> list[dict]:
    """One row per codec: means over the part's segments."""
    rows = {label(s): {"part": name, "codec": label(s), "n": 0} for s in specs}
    for i, item in enumerate(segments):
        frames, hands, K, faces = item if with_targets else (item, None, None, None)
        h, w = frames.shape[1:3]
        reference = {}
        for spec in specs:
            row = rows[label(spec)]
            folder = work / f"{name}{i}" / label(spec).replace(" ", "_")
            decoded, nbytes, enc, dec = store_round_trip(frames, spec, folder / "frames")
            acc = {"frames_bytes": nbytes, "frames_enc": enc, "frames_dec": dec, "frames_psnr": psnr(decoded, frames)}
            targets = {}
            if with_targets:
                drawn = overlay_targets(decoded, hands, K, w, h, KINDS, faces)
                for kind in KINDS:
                    back, kb, kenc, kdec = store_round_trip(drawn[kind], spec, folder / kind)
                    targets[kind] = back
                    acc |= {f"{kind}_bytes": kb, f"{kind}_enc": kenc, f"{kind}_dec": kdec}
            lat_clip = crop(decoded, args.latent_frames, None)
            latents = {"control": models.latent(lat_clip)}
            if with_targets:
                latents["skeleton"] = models.latent(crop(targets["skeleton"], args.latent_frames, None))
            feature = models.feature(crop(decoded, args.feature_frames, args.feature_crop))
            if codecs.is_lossless(spec):
                reference = {"frames": frames, "targets": targets, "latents": latents, "feature": feature}
            if with_targets:
                for kind in KINDS:
                    acc[f"{kind}_psnr"] = psnr(targets[kind], reference["targets"][kind])
            for key, z in latents.items():
                acc[f"lat_{key}"] = rel_l2(z, reference["latents"][key])
            acc["feature"] = rel_l2(feature, reference["feature"])
            for key, value in acc.items():
                row[key] = row.get(key, 0.0) + value
            row["n"] += 1
    out = []
    for row in rows.values():
        n = row.pop("n")
        out.append(
            {k: (v / n if isinstance(v, float | int) and k not in ("part", "codec") else v) for k, v in row.items()}
        )
    return out


def latent_bytes(models: Models, frames: np.ndarray, hands, K, faces, work: Path, count: int) -> dict[str, float]:
    """Bytes on disk of control + skeleton + mesh latents per storage dtype, measured on the first
    `count` frames and scaled to the whole segment by its number of latent frames."""
    full = (len(frames) - 1) // 4 + 1
    frames = crop(frames, count, None)
    hands = [hand for hand in hands if hand[0] < len(frames)]
    h, w = frames.shape[1:3]
    drawn = overlay_targets(frames, hands, K, w, h, KINDS, faces)
    z = {"control": models.latent(frames), **{k: models.latent(drawn[k]) for k in KINDS}}
    f, lh, lw = z["control"].shape[1:]
    grid = lat.grid_name(f, lh, lw)
    out = {}
    for dtype in lat.DTYPES:
        cache = lat.LatentCache(work / f"latents_{dtype}")
        cache.create_arrays({grid: 1}, list(KINDS), dtype)
        for name, value in z.items():
            cache.write(grid, name, 0, value)
        measured = sum(folder_bytes(work / f"latents_{dtype}" / lat.LATENTS / grid / n) for n in z)
        out[dtype] = measured * full / f
    return out


def feature_bytes(frames: int, height: int, width: int) -> int:
    """One tap of one segment in the feature cache: float16 [C, F_lat, H/16, W/16], no codec (the
    cache's default: activations compress poorly)."""
    return REAL_CHANNELS * ((frames - 1) // 4 + 1) * (height // 16) * (width // 16) * 2


# --------------------------------------------------------------------------- report


def mb(value: float) -> str:
    return f"{value / 1e6:.2f}"


def print_table(rows: list[dict], with_targets: bool) -> None:
    head = ["part", "codec", "frames MB", "enc f/s", "dec f/s", "PSNR dB"]
    if with_targets:
        head += ["skel MB", "skel PSNR", "mesh MB", "mesh PSNR"]
    head += ["ctrl lat rel L2"] + (["skel lat rel L2"] if with_targets else []) + [f"{TAP} rel L2"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        cells = [r["part"], r["codec"], mb(r["frames_bytes"]), f"{r['frames_enc']:.0f}", f"{r['frames_dec']:.0f}"]
        cells.append(f"{r['frames_psnr']:.2f}")
        if with_targets:
            for kind in KINDS:
                cells += [mb(r[f"{kind}_bytes"]), f"{r[f'{kind}_psnr']:.2f}"]
        cells.append(f"{r['lat_control']:.4f}")
        if with_targets:
            cells.append(f"{r['lat_skeleton']:.4f}")
        cells.append(f"{r['feature']:.4f}")
        print("| " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--segments", type=int, default=2)
    parser.add_argument("--frames", type=int, default=81)
    parser.add_argument("--width", type=int, default=672)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--codecs", default="lossless,jpeg:95,jpeg:90,jpeg:85,jpegxl:90")
    parser.add_argument("--latent-frames", type=int, default=17)
    parser.add_argument("--feature-frames", type=int, default=17)
    parser.add_argument("--feature-crop", default="240x336", help="HxW centre crop for the feature error; 'full'")
    parser.add_argument("--demo", action="store_true", help="also the demo clips (dataset=demo_video)")
    args = parser.parse_args()
    args.feature_crop = None if args.feature_crop == "full" else tuple(int(v) for v in args.feature_crop.split("x"))
    specs = [parse_codec(c) for c in args.codecs.split(",")]
    if not codecs.is_lossless(specs[0]):
        specs.insert(0, codecs.normalize(codecs.LOSSLESS))  # the reference every error is against
    models = Models()
    with tempfile.TemporaryDirectory(prefix="vidihand-storage-") as tmp:
        work = Path(tmp)
        real = synthetic_segments(args.segments, args.frames, args.width, args.height, work)
        size = f"{args.height}x{args.width}x{args.frames}"
        rows = measure_part(f"synthetic {size}", real, specs, models, args, work, with_targets=True)
        print(f"\n## Per segment ({args.segments} generated {size} segments, means)\n")
        print_table(rows, with_targets=True)
        if args.demo:
            demo = demo_segments(work)
            print(f"\n## Demo clips ({len(demo)} segments of 17x128x176, frames only: no labels)\n")
            print_table(measure_part("demo", demo, specs, models, args, work, with_targets=False), False)
        frames, hands, K, faces = real[0]
        sizes = latent_bytes(models, frames, hands, K, faces, work, args.latent_frames)
        print(
            "\n## Latents per segment (control + skeleton + mesh, tiny VAE values, bytes on disk, "
            f"measured on {args.latent_frames} frames and scaled to {args.frames})\n"
        )
        print("| dtype | MB |\n|---|---|")
        for dtype, value in sizes.items():
            print(f"| {dtype} | {mb(value)} |")
        print(
            f"\n## Features per tap per segment: {mb(feature_bytes(args.frames, args.height, args.width))} MB "
            f"(float16, C={REAL_CHANNELS}, no codec)"
        )


if __name__ == "__main__":
    main()
