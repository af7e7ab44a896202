"""Qualitative panels and the 3D recording, in process (vidihand/evaluation/qualitative.py,
frame_choice.py, inspection.py, recording.py): where the ground truth's joints land, that the three
views are views, that a miss stays empty, that the default frames are the rule's, and that a
recording reads back with rerun's own reader."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import cameras

from cache_schema import tables
from vidihand.evaluation import qualitative as Q
from vidihand.evaluation.frame_choice import choose_frames, frame_counts, parse_frames, spread_frames
from vidihand.hands.drawing import SIDE_COLORS as SKELETON_COLORS
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano

K = (150.0, 150.0, 80.0, 64.0)
SIZE = (160, 128)  # W, H


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return load_hand_models(write_synthetic_mano(tmp_path_factory.mktemp("mano"), seed=0))


def _hand(models, side, transl, bend=0.0):
    """(side, vertices, joints) of a MANO hand, fingers bent by `bend` radians, wrist at `transl`."""
    go = axis_angle_to_matrix(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
    pose = axis_angle_to_matrix(torch.full((1, 15, 3), bend, dtype=torch.float64) * torch.tensor([0, 0, 1.0]))
    out = models[side](go, pose, torch.zeros(1, 10, dtype=torch.float64))
    t = np.asarray(transl, np.float64)
    return side, out.vertices[0].numpy() + t, out.joints[0].numpy() + t


def _faces(models):
    return {side: m.faces for side, m in models.items()}


def _gt(models):
    return [_hand(models, "left", (-0.08, 0.02, 0.5), 0.2), _hand(models, "right", (0.08, 0.02, 0.5), 0.4)]


def test_the_ground_truth_columns_joints_are_drawn_where_they_project(models):
    gt = _gt(models)
    frame = np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)
    cells = Q.panel_cells(frame, K, SIZE, [Q.PanelColumn("ground truth", gt)], _faces(models), cell_height=256)
    joints_row = cells.cells[0][0]
    fx, fy, cx, cy = cells.K
    assert (fx, cx) == pytest.approx((300.0, 160.0))  # the 128-row frame drawn at 256 rows: K doubled
    for side, _, joints in gt:
        u, v = fx * joints[:, 0] / joints[:, 2] + cx, fy * joints[:, 1] / joints[:, 2] + cy
        inside = (u >= 0) & (u < joints_row.shape[1]) & (v >= 0) & (v < joints_row.shape[0])
        assert inside.sum() >= 15
        at = joints_row[np.floor(v[inside]).astype(int), np.floor(u[inside]).astype(int)].astype(int)
        # every joint's dot is drawn at its projection, in the side's skeleton colour
        assert np.abs(at - np.asarray(SKELETON_COLORS[side])).max(axis=1).max() <= 40, side
    assert (joints_row[:4, :4] == 128).all()  # and the frame is left alone away from the hands


def _hand_mask(cell: np.ndarray, empty: np.ndarray) -> np.ndarray:
    return np.abs(cell.astype(int) - empty.astype(int)).max(axis=-1) > 30


def test_views_a_to_c_differ_from_each_other_and_from_the_overlay(models):
    hand = [_hand(models, "right", (0.05, 0.03, 0.45), 0.5)]
    faces = _faces(models)
    cells = Q.panel_cells(None, K, SIZE, [Q.PanelColumn("ours", hand)], faces, cell_height=128)
    cw, ch = cells.cells[0][0].shape[1], cells.cells[0][0].shape[0]
    blank = np.zeros((ch, cw, 3), np.uint8)
    overlay = _hand_mask(Q.mesh_cell(blank, cells.K, hand, faces), blank)
    views = {}
    for k, view in enumerate(Q.VIEWPOINTS):
        empty = Q.render_view([], faces, cells.scene, view.name, (cw, ch))
        views[view.name] = _hand_mask(cells.cells[0][2 + k], empty)
        assert views[view.name].sum() > 30, view.name  # the hand is in every view

    def iou(a, b):
        return (a & b).sum() / (a | b).sum()

    masks = [overlay, *views.values()]
    for i in range(len(masks)):
        for j in range(i + 1, len(masks)):
            assert iou(masks[i], masks[j]) < 0.5, (i, j)
    # and the virtual cameras really look from three different directions at the hand
    dirs = [cells.scene.cameras[v.name].R[2] for v in Q.VIEWPOINTS]
    assert all(abs(float(a @ b)) < 0.9 for a, b in ((dirs[0], dirs[1]), (dirs[0], dirs[2]), (dirs[1], dirs[2])))


def test_a_method_that_misses_a_hand_leaves_that_slot_empty(models):
    gt = _gt(models)
    faces = _faces(models)
    frame = np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)
    columns = [Q.PanelColumn("ground truth", gt), Q.PanelColumn("baseline", [gt[0]], "L: TP, R: FN", ("right",))]
    cells = Q.panel_cells(frame, K, SIZE, columns, faces, cell_height=256)
    small, _ = Q.scaled_frame(frame, K, 256)
    right = _hand_mask(Q.mesh_cell(small, cells.K, [gt[1]], faces), small)  # where the right hand projects
    assert right.sum() > 200
    for row in (0, 1):  # 2D joints, mesh: nothing coloured where the right hand projects — only the
        # outline and its label, white on black (grey where anti-aliased on the grey frame)
        cell = cells.cells[1][row].astype(int)
        changed = right & (cell != small).any(axis=-1)
        assert (cell.max(axis=-1) - cell.min(axis=-1))[changed].max(initial=0) <= 12, row
        assert changed.mean() < right.mean() * 0.3  # mostly the plain frame
        gt_cell = cells.cells[0][row].astype(int)
        assert (gt_cell.max(axis=-1) - gt_cell.min(axis=-1))[right].max() > 60  # the ground truth drew it
    for k, view in enumerate(Q.VIEWPOINTS):  # 3D views: only the left hand, nothing in the right's place
        alone = Q.render_view([gt[0]], faces, cells.scene, view.name, cells.cells[1][2].shape[1::-1])
        assert (cells.cells[1][2 + k] == alone).all(), view.name
    panel = Q.qualitative_panel(frame, K, SIZE, columns, faces, "a title", cell_height=128)
    assert panel.ndim == 3 and panel.shape[1] > 2 * 128 * SIZE[0] / SIZE[1]  # two columns and the labels


def test_the_default_frames_are_the_rules(tmp_path, models):
    """Two segments of 5 frames, both hands everywhere. Ours misses the right hand of seg0 frame 4; a
    baseline misses the right hand of seg0 frame 2 and the left of seg1 frames 1 and 3. The frames
    where ours detects what the baseline misses win (seg0:2, then seg1:1 — nearest its middle, 2 —
    then seg1:3); the fourth is seg0's best left, farthest from frame 2: frame 0."""
    from vidihand.evaluation.inspection import evaluation_choices
    from vidihand.evaluation.metrics import evaluate_details

    segs = ["synthetic/s/000000", "synthetic/s/000005"]
    cams = cameras(segs, width=SIZE[0], height=SIZE[1], fx=K[0], fy=K[1])  # K's centre: (80, 64)
    gt = _gt(models)
    rows = [(s, f, side, j, v) for s in segs for f in range(5) for side, v, j in gt]

    def table(skip):
        kept = [r for r in rows if (r[0], r[1], r[2]) not in skip]
        return tables.hands_table(
            [r[0] for r in kept],
            [r[1] for r in kept],
            [r[2] for r in kept],
            [r[3] for r in kept],
            vertices=[r[4] for r in kept],
            global_orient=[np.eye(3)] * len(kept),
        )

    ground_truth = table(set())
    ours = table({(segs[0], 4, "right")})
    baseline = table({(segs[0], 2, "right"), (segs[1], 1, "left"), (segs[1], 3, "left")})
    details = {
        name: evaluate_details(ground_truth, t, cams, models)[1] for name, t in (("ours", ours), ("base", baseline))
    }
    picked = [(c.segment_id, c.frame, c.wins) for c in evaluation_choices(details, 4)]
    assert picked == [(segs[0], 2, 1), (segs[1], 1, 1), (segs[1], 3, 1), (segs[0], 0, 0)]
    # without a comparison: one frame per segment first, each its middle one (all frames tie)
    alone = evaluation_choices({"ours": details["ours"]}, 3)
    assert [(c.segment_id, c.frame) for c in alone] == [(segs[0], 2), (segs[1], 2), (segs[0], 0)]
    given = evaluation_choices(details, 4, parse_frames([f"{segs[1]}:4"], "frames"))
    assert [(c.segment_id, c.frame, c.hands) for c in given] == [(segs[1], 4, 2)]
    with pytest.raises(ValueError, match="frame 5 of synthetic/s/000005 is outside 0…4"):
        evaluation_choices(details, 4, [(segs[1], 5)])
    with pytest.raises(ValueError, match="is not SEGMENT:FRAME"):
        parse_frames(["synthetic/s/000000"], "evaluate.qualitative.frames")
    # the counting itself, and the video rule: one frame per equal stretch, the one with most hands
    counts = frame_counts(["a", "a"], np.array([0, 0]), np.array([1, 1]), np.array([1, 0]), np.array([1, 1]))
    assert counts == {("a", 0): (1, 2, 2)} and choose_frames(counts, 5)[0].frame == 0
    assert spread_frames(np.array([0, 2, 0, 0, 1, 1, 0, 0, 0, 2]), 2) == [1, 9]


def test_a_recording_reads_back_with_rerun(tmp_path, models):
    """Two segments through `write_recording`, read back with the pinned rerun's `RrdReader`: the
    entities, the frames on the timeline, the meshes' vertex and face counts, the intrinsics."""
    pytest.importorskip("rerun", reason="the recording needs the rerun-sdk (pip install 'vidihand[viewer]')")
    from rerun.chunk import RrdReader

    from vidihand.evaluation.recording import FrameErrors, HandRows, RecordingSegment, write_recording

    gt = _gt(models)

    def rows(n, ground_truth):
        frame = np.repeat(np.arange(n), 2)
        return HandRows(
            frame,
            ["left", "right"] * n,
            np.where(np.arange(2 * n) % 4 == 3, 0.2, 0.9),  # the right hand of odd frames below 0.5
            np.stack([gt[k % 2][1] for k in range(2 * n)]),
            np.stack([gt[k % 2][2] for k in range(2 * n)]),
            ground_truth=ground_truth,
        )

    intrinsics = {"a": (150.0, 151.0, 80.0, 64.0), "b": (120.0, 121.0, 70.0, 60.0)}
    segments = [
        RecordingSegment(
            name,
            k,
            SIZE[0],
            SIZE[1],
            np.arange(n) / 30.0,
            lambda n=n: np.zeros((n, SIZE[1], SIZE[0], 3), np.uint8),
            {"ground truth": rows(n, True), "ViDiHand (ours)": rows(n, False)},
            {"ViDiHand (ours)": FrameErrors(np.arange(n), ["left"] * n, {"mpjpe_mm": np.arange(n, dtype=float)})},
        )
        for (name, k), n in zip(intrinsics.items(), (4, 3))
    ]
    written = write_recording(tmp_path / "r.rrd", segments, _faces(models))
    assert written["frames"] == 7 and written["segments"] == 2 and written["rerun_version"] == "0.46.1"
    chunks = RrdReader(tmp_path / "r.rrd").stream().to_chunks()
    by_entity: dict[str, list] = {}
    for c in chunks:
        by_entity.setdefault(c.entity_path, []).append(c.to_record_batch())
    ours = "ViDiHand\\ \\(ours\\)"
    expected = {
        "/world/camera",
        "/world/camera/image",
        f"/world/camera/image/{ours}/left",
        "/world/camera/image/ground\\ truth/right",
        f"/world/hands/{ours}/right/mesh",
        "/world/hands/ground\\ truth/left/joints",
        f"/plots/score/{ours}/left",
        f"/plots/mpjpe_mm/{ours}/left",
        "/segment",
    }
    assert expected <= set(by_entity), sorted(by_entity)

    def column(entity, name):
        return [v for b in by_entity[entity] if name in b.schema.names for v in b.column(name).to_pylist()]

    frames = [
        f
        for f, blob in zip(column("/world/camera/image", "frame"), column("/world/camera/image", "EncodedImage:blob"))
        if blob
    ]
    assert sorted(frames) == list(range(7))  # every frame of both segments on the `frame` timeline
    mesh = f"/world/hands/{ours}/right/mesh"
    verts = [v for v in column(mesh, "Mesh3D:vertex_positions") if v]
    faces = [f for f in column(mesh, "Mesh3D:triangle_indices") if f]
    assert {len(v) for v in verts} == {778} and {len(f) for f in faces} == {1538}
    assert len(verts) == 4  # frames 0 and 2 of a, 0 and 2 of b: the right hand below the threshold is not drawn
    pinholes = column("/world/camera", "Pinhole:image_from_camera")
    fx, fy, cx, cy = intrinsics["a"]
    assert pinholes[0] == [[fx, 0.0, 0.0, 0.0, fy, 0.0, cx, cy, 1.0]]  # column-major 3x3
    fx, fy, cx, cy = intrinsics["b"]
    assert pinholes[1] == [[fx, 0.0, 0.0, 0.0, fy, 0.0, cx, cy, 1.0]]
    assert column("/world/camera", "Pinhole:resolution")[0] == [[float(SIZE[0]), float(SIZE[1])]]


def test_without_rerun_a_recording_is_refused_naming_the_extra(tmp_path, monkeypatch):
    import importlib.util
    import sys

    from stages.common import viewer_problem
    from vidihand.evaluation.recording import ViewerMissing, write_recording

    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    with pytest.raises(ViewerMissing, match=r"pip install 'vidihand\[viewer\]'"):
        write_recording(tmp_path / "r.rrd", [], {})
    assert not (tmp_path / "r.rrd").exists()
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rerun" else find_spec(name, *a))
    problem = viewer_problem("infer")
    assert problem.startswith("infer.recording=true") and "pip install 'vidihand[viewer]'" in problem
