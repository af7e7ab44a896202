"""The .glb export (vidihand/motion/gltf.py): valid glTF 2.0, and exact MANO when evaluated from the file alone
(`motion_fixtures.evaluate_mesh`: nothing but the file's own data, read with pygltflib)."""

from __future__ import annotations

import json

import numpy as np
import pygltflib as gl
import pytest
from motion_fixtures import (
    ABSENT,
    CAMERA,
    MISSING,
    accessor_array,
    evaluate_mesh,
    node_named,
    posed_table,
    synthetic_models,
    table_rows,
    validate,
)

from cache_schema import tables
from vidihand.motion.gltf import intrinsics_to_perspective, morph_target_names, write_glb
from vidihand.motion.skeleton import OPENCV_TO_YUP
from vidihand.motion.tracks import hand_tracks


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return synthetic_models(tmp_path_factory.mktemp("mano"))


# --------------------------------------------------------------------------- tests


@pytest.mark.parametrize("constant_betas", [False, True], ids=["betas_per_frame", "betas_constant"])
def test_glb_passes_the_khronos_validator_and_reproduces_mano(models, tmp_path, constant_betas):
    frames = 10
    times = 0.25 + np.arange(frames) / 30.0
    table = posed_table(models, frames, seed=1, constant_betas=constant_betas, times=times)
    path = write_glb(tmp_path / "hands.glb", hand_tracks(table, 0.5), models, CAMERA)

    report = validate(path)
    assert report["issues"]["numErrors"] == 0, json.dumps(report["issues"]["messages"][:20], indent=1)
    assert report["issues"]["numWarnings"] == 0, json.dumps(report["issues"]["messages"][:20], indent=1)

    doc = gl.GLTF2().load(str(path))
    vertices = tables.hand_array(table, "vertices")
    worst = 0.0
    for side in ("left", "right"):
        rows = table_rows(table, side)
        mesh_node = node_named(doc, f"{side}_hand")
        assert doc.meshes[doc.nodes[mesh_node].mesh].extras["targetNames"] == morph_target_names()
        for k in (0, 1, 4, 6, 9):  # keyframe k is frame k
            if k in MISSING[side] or k in ABSENT[side]:  # hidden (scale 0): the next test
                continue
            expected = vertices[rows[k]] @ OPENCV_TO_YUP.T  # camera frame → glTF world
            got = evaluate_mesh(doc, mesh_node, k)
            worst = max(worst, np.abs(got - expected).max())
    assert worst < 1e-4, f"glb vs MANO: {worst * 1000:.4f} mm"  # the bound, 0.1 mm
    assert worst < 2e-6  # what float32 storage allows; measured ≈ 3e-7 m

    # Animated bone translations only where the shape changes over the video
    (animation,) = doc.animations
    moved = {doc.nodes[c.target.node].name for c in animation.channels if c.target.path == "translation"}
    assert ("left_index1" in moved) is (not constant_betas)
    assert {"left_wrist", "right_wrist"} <= moved
    np.testing.assert_allclose(accessor_array(doc, animation.samplers[0].input), times, rtol=1e-6)


def test_absent_frames_hide_the_hand_and_the_camera_is_the_videos(models, tmp_path):
    table = posed_table(models, 10, seed=2)
    path = write_glb(tmp_path / "hands.glb", hand_tracks(table, 0.5, fps=30.0), models, CAMERA)
    doc = gl.GLTF2().load(str(path))
    (animation,) = doc.animations
    for side in ("left", "right"):
        wrist = node_named(doc, f"{side}_wrist")
        (ch,) = [c for c in animation.channels if c.target.node == wrist and c.target.path == "scale"]
        assert animation.samplers[ch.sampler].interpolation == "STEP"
        scale = accessor_array(doc, animation.samplers[ch.sampler].output)[:, 0]
        hidden = set(ABSENT[side]) | set(MISSING[side])
        assert [int(t) for t in np.flatnonzero(scale == 0)] == sorted(hidden)
        assert np.all(scale[[t for t in range(10) if t not in hidden]] == 1)
    (camera,) = doc.cameras
    assert camera.perspective.yfov == pytest.approx(2 * np.arctan(480 / (2 * 500.0)))
    assert camera.perspective.aspectRatio == pytest.approx(640 * 500.0 / (480 * 520.0))
    cam_node = doc.nodes[node_named(doc, "video_camera")]
    assert cam_node.camera == 0 and cam_node.rotation is None and cam_node.translation is None


def test_the_glTF_camera_projects_like_the_pinhole_camera():
    """A point on the image's top-right corner ray lands on the glTF frustum's corner."""
    cam = {"fx": 400.0, "fy": 450.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    p = intrinsics_to_perspective(cam)
    x, y, z = (640 - 320) / 400.0, (0 - 240) / 450.0, 1.0  # OpenCV ray through pixel (640, 0)
    gx, gy, gz = np.array([x, y, z]) @ OPENCV_TO_YUP.T
    ndc_y = gy / (-gz * np.tan(p["yfov"] / 2))
    ndc_x = gx / (-gz * np.tan(p["yfov"] / 2) * p["aspectRatio"])
    assert (ndc_x, ndc_y) == pytest.approx((1.0, 1.0))
