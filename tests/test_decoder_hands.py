"""vidihand.inference.decoder_hands: one segment's decoder output -> `hands` rows (predict and infer)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from cache_schema import tables
from vidihand.inference import decoder_hands


def _output(t: int) -> SimpleNamespace:
    g = torch.Generator().manual_seed(0)
    shapes = {
        "vis_logit": (1, t, 2),
        "joints3d": (1, t, 2, 21, 3),
        "vertices": (1, t, 2, 778, 3),
        "global_orient": (1, t, 2, 3, 3),
        "hand_pose": (1, t, 2, 15, 3, 3),
        "betas": (1, t, 2, 10),
    }
    return SimpleNamespace(**{k: torch.randn(*s, generator=g) for k, s in shapes.items()})


def test_every_kept_frame_and_both_slots_become_rows_numbered_from_first_frame():
    out = _output(5)
    table = decoder_hands(out, "video", range(2, 5), first_frame=10)
    assert table.schema == tables.HANDS_SCHEMA
    assert table.column("frame").to_pylist() == [12, 12, 13, 13, 14, 14]
    assert table.column("side").to_pylist() == ["left", "right"] * 3
    assert set(table.column("segment_id").to_pylist()) == {"video"}
    expected = torch.sigmoid(out.vis_logit[0, 2:]).numpy().reshape(-1)
    np.testing.assert_array_equal(np.asarray(table.column("score"), np.float32), expected)
    np.testing.assert_array_equal(tables.hand_array(table, "joints3d"), out.joints3d[0, 2:].numpy().reshape(6, 21, 3))
    np.testing.assert_array_equal(
        tables.hand_array(table, "hand_pose"), out.hand_pose[0, 2:].numpy().reshape(6, 15, 3, 3)
    )


def test_a_whole_segment_numbers_its_frames_from_zero():
    table = decoder_hands(_output(3), "seg", range(3))
    assert table.num_rows == 6 and table.column("frame").to_pylist() == [0, 0, 1, 1, 2, 2]
