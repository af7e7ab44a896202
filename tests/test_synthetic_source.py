import pickle

import numpy as np
import pytest
import torch

from vidihand.hands.geometry import project_points
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano
from vidihand.sources.base import SequenceInfo, Source, SourceError
from vidihand.sources.synthetic import (
    LABEL_BACKGROUND,
    LABEL_LEFT,
    LABEL_OCCLUDER,
    LABEL_RIGHT,
    SyntheticSource,
)


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    return write_synthetic_mano(tmp_path_factory.mktemp("mano"))


@pytest.fixture(scope="module")
def source(mano_dir):
    # The embedded default size: 24 sequences x 34 frames at 128 x 160.
    return SyntheticSource(
        hand_model_path=str(mano_dir),
        num_sequences=24,
        frames_per_sequence=34,
        width=160,
        height=128,
        fps=30.0,
        seed=0,
        test_fraction=0.25,
    )


@pytest.fixture(scope="module")
def rendered(source):
    """Every frame with its labels and depth, plus the annotations, of every sequence."""
    out = {}
    for info in source.sequences():
        layers = [source.render_frame(info, t) for t in range(info.num_frames)]
        out[info.sequence] = (info, layers, source.read_hands(info))
    return out


def test_sequences_and_splits(source):
    infos = source.sequences()
    assert isinstance(source, Source) and source.dataset == "synthetic"
    assert [i.sequence for i in infos] == [f"seq_{k:04d}" for k in range(24)]
    assert sum(i.split == "test" for i in infos) == 6 and {i.split for i in infos} == {"train", "test"}
    assert all((i.width, i.height, i.num_frames, i.fps, i.dataset) == (160, 128, 34, 30.0, "synthetic") for i in infos)
    assert [i.split for i in infos] == [i.split for i in source.sequences()]
    other = SyntheticSource(source.hand_model_path, num_sequences=24, seed=1).sequences()
    assert [i.split for i in other] != [i.split for i in infos]
    K = source.intrinsics(infos[0])
    assert (K.cx, K.cy) == (80.0, 64.0) and K.fx == K.fy > 0


def test_frames_are_deterministic_and_source_pickles(source, rendered, mano_dir):
    info = source.sequences()[5]
    frames = list(source.read_frames(info))
    assert len(frames) == 34 and frames[0].shape == (128, 160, 3) and frames[0].dtype == np.uint8
    assert all(np.array_equal(f, layer[0]) for f, layer in zip(frames, rendered[info.sequence][1]))
    twin = pickle.loads(pickle.dumps(SyntheticSource(hand_model_path=str(mano_dir), seed=0)))
    again = list(twin.read_frames(info))
    assert b"".join(f.tobytes() for f in again) == b"".join(f.tobytes() for f in frames)
    hands_a, hands_b = source.read_hands(info), twin.read_hands(info)
    assert len(hands_a) == len(hands_b)
    for a, b in zip(hands_a, hands_b):
        assert (a.frame, a.side) == (b.frame, b.side) and np.array_equal(a.vertices, b.vertices)
    different = SyntheticSource(hand_model_path=str(mano_dir), seed=3)
    assert not np.array_equal(next(different.read_frames(info)), frames[0])
    # Frames move: the clip is not a still image.
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1.0


def test_annotations_are_the_mano_layer_output(source, rendered, mano_dir):
    models = load_hand_models(mano_dir)
    checked = 0
    for info, _, hands in list(rendered.values())[:8]:
        for side in ("left", "right"):
            hs = [h for h in hands if h.side == side]
            if not hs:
                continue
            for h in hs:
                assert h.joints3d.shape == (21, 3) and h.vertices.shape == (778, 3)
                assert h.global_orient.shape == (3, 3) and h.hand_pose.shape == (15, 3, 3) and h.betas.shape == (10,)
                assert np.allclose(h.global_orient.T @ h.global_orient, np.eye(3), atol=1e-10)
            with torch.no_grad():
                out = models[side](
                    *(
                        torch.from_numpy(np.stack([getattr(h, k) for h in hs]))
                        for k in ("global_orient", "hand_pose", "betas")
                    )
                )
            wrist = np.stack([h.joints3d[0] for h in hs])[:, None]
            assert np.allclose(out.joints.numpy() + wrist, np.stack([h.joints3d for h in hs]), atol=1e-10)
            assert np.allclose(out.vertices.numpy() + wrist, np.stack([h.vertices for h in hs]), atol=1e-10)
            checked += len(hs)
    assert checked > 100


def test_scene_variety(rendered):
    hand_counts, wrists, offscreen, frames_with_occluder = set(), [], 0, 0
    for info, layers, hands in rendered.values():
        per_frame = {}
        for h in hands:
            per_frame.setdefault(h.frame, []).append(h)
        counts = {len(per_frame.get(t, [])) for t in range(info.num_frames)}
        assert len(counts) == 1  # a hand present in a sequence is annotated in every frame
        hand_counts |= counts
        for h in hands:
            wrists.append(h.joints3d[0, 2])
            uv = project_points(h.joints3d, np.array([120.0, 120.0, 80.0, 64.0]))
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < 160) & (uv[:, 1] >= 0) & (uv[:, 1] < 128)
            offscreen += not inside.any()
        for frame, labels, depth in layers:
            frames_with_occluder += (labels == LABEL_OCCLUDER).any()
    assert hand_counts == {0, 1, 2}
    assert 0.3 - 1e-9 <= min(wrists) and max(wrists) <= 0.8 + 1e-9
    assert offscreen > 10  # hands that left (or have not yet entered) the frame are still annotated
    assert frames_with_occluder > 30


def test_projected_joints_land_on_their_hand_or_behind_something_nearer(source, rendered):
    """A visible GT joint's pixel shows its own hand; otherwise something nearer than the joint
    (an occluder or the other hand) covers it — never the bare background."""
    K = source.intrinsics(source.sequences()[0])
    Kv = np.array([K.fx, K.fy, K.cx, K.cy])
    on_own, covered, tips_ok, tips = 0, 0, 0, 0
    for info, layers, hands in rendered.values():
        for h in hands:
            frame, labels, depth = layers[h.frame]
            own = LABEL_LEFT if h.side == "left" else LABEL_RIGHT
            uv = project_points(h.joints3d, Kv)
            for j, (u, v) in enumerate(uv):
                if not (0 <= u < 160 and 0 <= v < 128):
                    continue
                r, c = int(v), int(u)
                # Tips are surface vertices on the silhouette, and the wrist is the centre of MANO's
                # open wrist ring, which can be seen edge-on as a sub-pixel sliver: allow ±1 px.
                if j in (0, 4, 8, 12, 16, 20):
                    tips += 1
                    window = np.s_[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2]
                    tips_ok += (labels[window] == own).any() or (depth[window] < h.joints3d[j, 2]).any()
                    continue
                if labels[r, c] == own:
                    on_own += 1
                    assert depth[r, c] <= h.joints3d[j, 2] + 1e-9  # the skin is in front of the joint
                else:
                    assert labels[r, c] != LABEL_BACKGROUND, (info.sequence, h.frame, h.side, j)
                    assert depth[r, c] < h.joints3d[j, 2]
                    covered += 1
    assert on_own > 3000 and covered > 20
    assert tips_ok == tips and tips > 500


def test_hand_pixels_look_different_from_their_surroundings(rendered):
    # The rendered frame really carries the hands: hand pixels vs the ring of background around them.
    diffs = []
    for info, layers, hands in rendered.values():
        for frame, labels, _ in layers[::8]:
            hand = (labels == LABEL_LEFT) | (labels == LABEL_RIGHT)
            if hand.sum() < 30:
                continue
            diffs.append(np.abs(frame[hand].mean(0) - frame[~hand].mean(0)).max())
    assert len(diffs) > 20 and np.median(diffs) > 10


def test_bad_sequence_names_are_rejected(source):
    bad = SequenceInfo("synthetic", "seq_0099", "train", 34, 160, 128, 30.0)
    with pytest.raises(SourceError, match="outside"):
        list(source.read_frames(bad))
    with pytest.raises(SourceError, match="seq_NNNN"):
        source.read_hands(SequenceInfo("synthetic", "other", "train", 34, 160, 128, 30.0))
    # Without `extra`, the index comes from the name.
    named = SequenceInfo("synthetic", "seq_0002", "train", 34, 160, 128, 30.0)
    assert np.array_equal(next(source.read_frames(named)), next(source.read_frames(source.sequences()[2])))


def test_mesh_overlay_of_the_ground_truth_covers_occluded_hands(source, rendered):
    """What the render stage will do: the GT overlay is drawn over occluders too, at its own pixels."""
    from vidihand.hands.render import LEFT_COLOR, RIGHT_COLOR, draw_mesh_overlay

    K = source.intrinsics(source.sequences()[0])
    models = source.models()
    faces = {side: m.faces for side, m in models.items()}
    checked = 0
    for info, layers, hands in rendered.values():
        for h in hands:
            frame, labels, depth = layers[h.frame]
            if not (labels == LABEL_OCCLUDER).any():
                continue
            out = draw_mesh_overlay(frame, [(h.side, h.vertices)], faces, (K.fx, K.fy, K.cx, K.cy), alpha=1.0)
            color = np.array(LEFT_COLOR if h.side == "left" else RIGHT_COLOR, float)
            changed = np.any(out != frame, axis=-1)
            # Under the occluder, wherever the overlay drew, the pixel now carries the side's
            # colour (shaded: a common factor), not the occluder's.
            hidden = changed & (labels == LABEL_OCCLUDER)
            if hidden.sum() < 5:
                continue
            ratio = out[hidden] / color
            assert (np.ptp(ratio, axis=1) < 0.05).mean() > 0.95
            checked += 1
    assert checked > 3


def test_decode_keeps_the_moving_camera_of_every_segment_frame(tmp_path):
    """decode's own plan and work function (no CLI, no Ray) on a tiny synthetic dataset: each segment
    frame's `camera_poses` row is the source's pose of that sequence frame (segment start + frame);
    the poses are rigid, move, and are a pure function of the seed; the records vouch for them
    (`verify`), the merge gathers them, and a store whose items predate them has none (None)."""
    import stages  # noqa: F401 — registers the stages
    from cache_schema import artifact as art
    from cache_schema import tables
    from cache_schema.segments import CAMERA_POSES, SegmentStore, table_checksum
    from pipeline.config import load_config
    from pipeline.context import RunContext
    from pipeline.stage import REGISTRY
    from stages.decode import _stem, decode_item

    mano = write_synthetic_mano(tmp_path / "mano")
    overrides = [
        "dataset.kwargs.num_sequences=2",
        "dataset.kwargs.frames_per_sequence=11",
        "dataset.kwargs.width=48",
        "dataset.kwargs.height=32",
        "dataset.preprocess.height=32",
        "dataset.segment.num_frames=5",
        "hand_model=mano",
        f"hand_model.path={mano}",
        f"paths.root={tmp_path / 'run'}",
    ]
    ctx = RunContext(load_config(overrides))
    stage = REGISTRY["decode"]
    plan = stage.planned(ctx)
    art.open_or_create(plan.root, plan.schema.name, plan.schema.version, plan.provenance_inputs, plan.meta)
    stage.prepare(ctx, plan)
    for payload in stage.payloads(ctx, plan, plan.items):
        assert decode_item(payload)["segments"] == 2  # 11 frames: two segments of 5, the tail dropped
    store = SegmentStore(plan.root)
    for item in plan.items:
        assert stage.verify(plan, item, art.read_done(plan.root, item.item_id))
    stage.finalize(ctx, plan, plan.items)

    source = SyntheticSource(hand_model_path=str(mano), num_sequences=2, frames_per_sequence=11, width=48, height=32)
    cams = store.cameras()
    poses = store.camera_poses(cams)
    assert poses.num_rows == 4 * 5 and poses.schema == tables.CAMERA_POSES_SCHEMA
    R, t = tables.camera_pose_arrays(poses)
    for info in source.sequences():
        want = source.read_camera_poses(info)
        assert want.shape == (11, 4, 4)
        np.testing.assert_allclose(
            np.einsum("tji,tjk->tik", want[:, :3, :3], want[:, :3, :3]), np.tile(np.eye(3), (11, 1, 1)), atol=1e-12
        )
        assert np.ptp(want[:, :3, 3], axis=0).max() > 0.01  # the camera moves
        np.testing.assert_array_equal(want, source.read_camera_poses(info))  # and always the same way
        for start in (0, 5):
            sid = f"synthetic/{info.sequence}/{start:06d}"
            mine = np.flatnonzero(np.asarray(poses.column("segment_id").to_pylist()) == sid)
            assert poses.column("frame").to_pylist()[mine[0] : mine[-1] + 1] == list(range(5))
            np.testing.assert_array_equal(R[mine], want[start : start + 5, :3, :3])  # float64: exact
            np.testing.assert_array_equal(t[mine], want[start : start + 5, :3, 3])
    # The world-frame hand of the ground truth is that pose applied to the camera-frame one.
    checked = 0
    for info in source.sequences():
        pose = source.read_camera_poses(info)
        plan_hands = {h.side: h for h in source._plan(info.extra["index"]).hands}
        for start in (0, 5):
            hands = store.hands_for(f"synthetic/{info.sequence}/{start:06d}")
            joints = tables.hand_array(hands, "joints3d")
            for i, (frame, side) in enumerate(zip(hands.column("frame").to_pylist(), hands.column("side").to_pylist())):
                R_f, t_f = pose[start + frame, :3, :3], pose[start + frame, :3, 3]
                exact = plan_hands[side].joints[start + frame] @ R_f.T + t_f  # the generator's float64 hand
                np.testing.assert_allclose(joints[i] @ R_f.T + t_f, exact, atol=1e-6)  # float32 camera joints
                checked += 1
    assert checked > 0

    # A store whose items were decoded before camera poses were kept: an item without the part is
    # checksummed over its three tables (what its record then holds), the merge writes no
    # camera_poses table and readers get None. (Here the part is removed from a new item, whose
    # record covers it: that item no longer verifies, and is redone.)
    for item in plan.items:
        stem = _stem(item.item_id)
        (store.item_dir(stem) / CAMERA_POSES).unlink()
        assert store.item_checksum(stem) == table_checksum(*store.read_item_tables(stem))
        assert not stage.verify(plan, item, art.read_done(plan.root, item.item_id))
    (plan.root / CAMERA_POSES).unlink()
    stage.finalize(ctx, plan, plan.items)
    assert not store.has_camera_poses() and store.camera_poses() is None
