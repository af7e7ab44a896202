"""What Blender shows of `hands.glb`: one frame rendered through the glTF's own camera, beside our overlay.

    make demo
    python -m vidihand.sources.clips demo_data/clips
    python -m pipeline run stage=infer infer.inputs=[demo_data/clips] \
        infer.model=runs/synthetic/model/L15_s7 infer.formats=[parquet,glb]
    python docs/blender_frame.py runs/synthetic/infer/clip_00 [--frame 8] [--out docs/blender_frame.png]

Needs Blender as a Python module (`pip install 'vidihand[blender]'`). The glb is imported the way the
FBX export imports it (`vidihand.motion.fbx.import_glb`: shape-key ranges widened, the video's frame
rate, size and principal point on the camera), the scene's camera is the glb's `video_camera`, and
Cycles renders video frame `--frame` on the CPU at the video's size over a transparent background,
composited on the input video's own frame (`summary.json`'s `path`). Left: `overlay.mp4`'s frame (our
drawing of the same hands); right: Blender's. Where the two agree, Blender sees the hands where the
video does. (Only frames with a hand show one; the overlay's drawing style is its own.)

(It lives in docs/, not benchmarks/: `make bench` runs every script there, and this one needs an
infer output and Blender.)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def video_frame(video: Path, index: int) -> np.ndarray:
    """[H, W, 3] uint8 BGR: frame `index` of `video`."""
    capture = cv2.VideoCapture(str(video))
    try:
        for _ in range(index + 1):
            ok, frame = capture.read()
            if not ok:
                raise SystemExit(f"{video}: has no frame {index}")
    finally:
        capture.release()
    return frame


def render_through_the_glb_camera(glb: Path, frame: int, samples: int) -> np.ndarray:
    """[H, W, 4] uint8 BGRA: Blender's Cycles render of the glb's hands at video frame `frame`."""
    from vidihand.motion.fbx import import_glb

    bpy = import_glb(glb)
    scene = bpy.context.scene
    scene.camera = next(o for o in scene.objects if o.type == "CAMERA")
    scene.frame_set(scene.frame_start + frame)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.render.film_transparent = True
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    # A light at the camera: the imported scene has none, and the hands are lit from the viewer's side.
    light = bpy.data.objects.new("viewer_light", bpy.data.lights.new("viewer_light", type="SUN"))
    light.matrix_world = scene.camera.matrix_world
    light.data.energy = 3.0
    scene.collection.objects.link(light)
    with tempfile.TemporaryDirectory() as tmp:
        scene.render.filepath = str(Path(tmp) / "frame.png")
        bpy.ops.render.render(write_still=True)
        return cv2.imread(scene.render.filepath, cv2.IMREAD_UNCHANGED)


def composite(under: np.ndarray, over: np.ndarray) -> np.ndarray:
    """`over` (BGRA) alpha-blended on `under` (BGR), same size."""
    alpha = over[..., 3:4].astype(np.float32) / 255.0
    return (over[..., :3] * alpha + under * (1.0 - alpha)).astype(np.uint8)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("infer_dir", type=Path, help="an infer output folder holding hands.glb and overlay.mp4")
    parser.add_argument("--frame", type=int, default=8, help="the video frame (0-based)")
    parser.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "blender_frame.png")
    args = parser.parse_args(argv)
    glb, overlay = args.infer_dir / "hands.glb", args.infer_dir / "overlay.mp4"
    for need in (glb, overlay):
        if not need.is_file():
            raise SystemExit(f"{need}: not found; run infer with infer.formats=[parquet,glb] (see the docstring)")
    ours = video_frame(overlay, args.frame)
    source = Path(json.loads((args.infer_dir / "summary.json").read_text())["path"])
    blender = render_through_the_glb_camera(glb, args.frame, args.samples)
    if blender.shape[:2] != ours.shape[:2]:
        raise SystemExit(f"Blender rendered {blender.shape[:2]} (rows, columns), the overlay is {ours.shape[:2]}")
    raw = video_frame(source, args.frame)
    if raw.shape[:2] != ours.shape[:2]:  # a rotated or resized input: the overlay's frame is the reference
        raw = cv2.resize(raw, (ours.shape[1], ours.shape[0]), interpolation=cv2.INTER_AREA)
    gap = np.full((ours.shape[0], 4, 3), 255, np.uint8)
    picture = np.hstack([ours, gap, composite(raw, blender)])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), picture, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"{args.out}: our overlay (left) and Blender through the glTF camera (right), frame {args.frame}")


if __name__ == "__main__":
    main()
