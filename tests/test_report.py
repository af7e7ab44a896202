"""report.md and its plots; the paper's published rows."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import cameras
from matplotlib.image import imread

from cache_schema.tables import hands_table
from vidihand.evaluation import metrics as M
from vidihand.evaluation import published as P
from vidihand.evaluation.report import (
    PLOT_FILES,
    TIMELINE_STATES,
    timeline_states,
    write_comparison_report,
    write_report,
)

SEG = "arctic/s01_box/000000"


class _Canon:
    def canonical_joints(self):
        return np.c_[np.linspace(0, 0.1, 21), np.zeros(21), np.zeros(21)]


def _hand(u, z=1.0):
    """Joints and vertices of a hand centred at pixel (u, 40) of a fx=100, cx=50, cy=40 camera."""
    px = np.c_[u + np.arange(21) % 5 - 2.0, 40 + np.arange(21) // 5 - 2.0]
    joints = np.c_[(px[:, 0] - 50) / 100 * z, (px[:, 1] - 40) / 100 * z, np.full(21, z) + 0.01 * (np.arange(21) % 3)]
    corners = np.array([[(u - 60) / 100 * z, -0.1 * z, z], [(u - 40) / 100 * z, 0.1 * z, z]])
    return joints, np.repeat(corners, 389, axis=0)


def _scene():
    """Frames 0–5: left always annotated; predicted in 0–3 (TP) and 5 (TP); a false right in frame 2."""
    cams = cameras([SEG], width=100, height=80, fx=100.0, num_frames=6)
    j, v = _hand(30.0)
    gt = hands_table([SEG] * 6, range(6), ["left"] * 6, [j] * 6, vertices=[v] * 6, global_orient=[np.eye(3)] * 6)
    jr, vr = _hand(75.0)
    frames = [0, 1, 2, 3, 5, 2]
    pred = hands_table(
        [SEG] * 6,
        frames,
        ["left"] * 5 + ["right"],
        [j] * 5 + [jr],
        vertices=[v] * 5 + [vr],
        global_orient=[np.eye(3)] * 6,
    )
    return M.evaluate_details(gt, pred, cams, {"left": _Canon(), "right": _Canon()})


def test_published_rows_are_the_papers_main_table():
    assert P.COLUMNS == M.METRIC_KEYS
    for dataset in ("arctic", "hot3d", "hoi4d"):
        rows = P.published_rows(dataset)
        assert list(rows) == [
            "InterWild",
            "HaMeR",
            "Hamba",
            "WildHands",
            "OmniHands",
            "WiLoR",
            "Dyn-HaMR",
            "HaWoR",
            "ViDiHand",
        ]
        assert all(len(r) == 9 for r in rows.values())
    assert P.published_rows("ARCTIC")["ViDiHand"]["facc"] == 0.997
    assert P.published_rows("arctic")["WiLoR"]["epe_p"] == 71.527
    assert P.published_rows("hot3d")["HaWoR"]["epe_p"] == 327.294
    assert P.published_rows("hoi4d")["OmniHands"]["ct_p"] == 0.108
    assert P.published_rows("hoi4d")["ViDiHand"]["jitter"] == 4.010
    assert P.published_per_side_f1("hoi4d")["OmniHands"] == {"left": 0.385, "right": 0.962, "total": 0.834}
    # The per-side table's totals are the main table's F1 column.
    for dataset in ("arctic", "hot3d", "hoi4d"):
        for method, f1 in P.published_per_side_f1(dataset).items():
            assert f1["total"] == P.published_rows(dataset)[method]["f1"], (dataset, method)
    assert P.published_rows("synthetic") == {} and P.published_per_side_f1("egodex") == {}


def test_report_lists_our_row_then_the_labelled_published_rows(tmp_path):
    m, details = _scene()
    assert (m["tp"], m["fn"], m["fp"]) == (5, 1, 1)
    path = write_report(tmp_path, m, details, "arctic", "my-method")
    text = path.read_text()
    header = next(line for line in text.splitlines() if line.startswith("| Method | Source | FAcc"))
    titles = [c.strip() for c in header.strip("|").split("|")][2:]
    assert titles == [P.COLUMN_TITLES[c] for c in M.METRIC_KEYS]
    ours = next(line for line in text.splitlines() if line.startswith("| **my-method** | this run | 0."))
    cells = [c.strip() for c in ours.strip("|").split("|")]
    # FAcc: frames 0,1,3,5 perfect; 2 has an FP, 4 an FN → 4/6. Recall 5/6, precision 5/6.
    assert cells[2:5] == ["0.667", "0.833", "0.833"]
    published = [line for line in text.splitlines() if "| published (paper) |" in line]
    assert len(published) == 9 and published[-1].startswith("| ViDiHand | published (paper) | 0.997 | 0.999")
    assert "not by this run" in text
    for name in PLOT_FILES.values():
        assert f"]({name})" in text
        image = imread(tmp_path / name)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
        assert image[..., :3].std() > 0.01  # something was drawn


def test_report_for_a_dataset_outside_the_paper_has_no_published_rows(tmp_path):
    m, details = _scene()
    m = dict(m, jitter=None)
    text = write_report(tmp_path, m, details, "synthetic", "tiny").read_text()
    assert "published" not in text
    ours = next(line for line in text.splitlines() if line.startswith("| **tiny** | this run | 0."))
    assert ours.rstrip().endswith("| — |")  # a null metric is a dash, not 0 or nan


def test_timeline_states_per_frame_and_side():
    _, details = _scene()
    grid = timeline_states(details)[SEG]
    names = [[TIMELINE_STATES[k] for k in r] for r in grid]
    assert names[0] == ["TP", "TP", "TP", "TP", "FN", "TP"]
    assert names[1] == ["no hand", "no hand", "FP", "no hand", "no hand", "no hand"]


def test_samples_detail_lists_every_on_screen_ground_truth():
    _, details = _scene()
    s = details.samples.to_pydict()
    assert s["frame"] == [0, 1, 2, 3, 4, 5]
    assert s["status"] == ["tp", "tp", "tp", "tp", "fn", "tp"]
    assert s["pred_row"] == [0, 1, 2, 3, -1, 4]
    assert s["visible_fraction"] == pytest.approx([1.0] * 6)
    assert s["mpjpe"][0] == pytest.approx(0.0, abs=1e-9) and s["mpjpe"][4] > 10.0  # FN carries its placeholder


def test_comparison_report_marks_the_better_value_of_each_pair(tmp_path):
    comparison = {
        "metrics": {"A": {c: 0.5 for c in M.METRIC_KEYS}, "B": dict({c: 1.0 for c in M.METRIC_KEYS}, jitter=None)},
        "per_side_f1": {
            "A": {"left": 0.9, "right": 0.8, "total": 0.85},
            "B": {"left": 1.0, "right": 1.0, "total": 1.0},
        },
        "co_predicted": [
            {
                "a": "A",
                "b": "B",
                "samples": 7,
                "a_metrics": dict(mpjpe=20.0, pa_mpjpe=9.0, epe=15.0, go=12.0, ct=0.05),
                "b_metrics": dict(mpjpe=21.0, pa_mpjpe=8.0, epe=15.0, go=None, ct=0.04),
            }
        ],
    }
    text = write_comparison_report(tmp_path, comparison, "hot3d").read_text()
    assert (
        "| A | B | 7 | **20.000** / 21.000 | 9.000 / **8.000** | 15.000 / 15.000 | 12.000 / — | 0.050 / **0.040** |"
        in text
    )
    assert "| **B** | this run | 1.000 |" in text and text.count("| published (paper) |") == 9
    assert "| A | 0.900 | 0.800 | 0.850 |" in text
