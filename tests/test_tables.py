"""`cameras` / `hands` table I/O and validation: each problem is a clear error naming the row."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from helpers import cameras

from cache_schema import tables
from cache_schema.tables import TableError


def cams():
    return cameras(["d/s/000000"], num_frames=3)


def hands(n=2, **overrides):
    values = dict(
        segment_id=["d/s/000000"] * n,
        frame=list(range(n)),
        side=["left"] * n,
        joints3d=[np.full((21, 3), 0.1 * (i + 1)) for i in range(n)],
    )
    values.update(overrides)
    return tables.hands_table(**values)


def test_round_trip_keeps_values_and_nulls(tmp_path):
    table = hands(2, vertices=[None, np.ones((778, 3))])
    tables.write_table(table, tmp_path / "h.parquet")
    back = tables.read_hands(tmp_path / "h.parquet", cameras=cams(), ground_truth=True)
    assert np.allclose(tables.hand_array(back, "joints3d")[1], 0.2)
    assert (
        np.isnan(tables.hand_array(back, "vertices")[0]).all() and tables.hand_array(back, "vertices")[1].sum() == 2334
    )


def test_variable_length_lists_are_accepted_when_their_length_is_right_and_named_when_not(tmp_path):
    ok = pa.table(
        {
            "segment_id": ["d/s/000000"],
            "frame": pa.array([0], pa.int64()),
            "side": ["right"],
            "score": [0.9],
            "joints3d": [[0.1] * 63],
            "vertices": pa.array([None], pa.list_(pa.float64())),
            "global_orient": [[1.0, 0, 0, 0, 1, 0, 0, 0, 1]],
            "hand_pose": pa.array([None], pa.list_(pa.float64())),
            "betas": pa.array([None], pa.list_(pa.float64())),
        }
    )
    pq.write_table(ok, tmp_path / "ok.parquet")
    assert tables.read_hands(tmp_path / "ok.parquet").num_rows == 1
    bad = ok.set_column(ok.schema.get_field_index("joints3d"), "joints3d", pa.array([[0.1] * 60]))
    pq.write_table(bad, tmp_path / "bad.parquet")
    with pytest.raises(
        TableError,
        match=r"bad.parquet: hands row 0 \(segment d/s/000000, frame 0, side right\): "
        r"column 'joints3d' has 60 values, expected 63",
    ):
        tables.read_hands(tmp_path / "bad.parquet")


def test_wrong_column_type_and_missing_column(tmp_path):
    table = hands(1)
    wrong = table.set_column(table.schema.get_field_index("frame"), "frame", pa.array(["zero"]))
    pq.write_table(wrong, tmp_path / "w.parquet")
    with pytest.raises(TableError, match="column 'frame' has type string, expected int32"):
        tables.read_hands(tmp_path / "w.parquet")
    pq.write_table(table.drop(["betas"]), tmp_path / "m.parquet")
    with pytest.raises(TableError, match=r"lacks column\(s\) \['betas'\]"):
        tables.read_hands(tmp_path / "m.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    with pytest.raises(TableError, match="junk.parquet: not a readable Parquet file"):
        tables.read_hands(tmp_path / "junk.parquet")


@pytest.mark.parametrize(
    "case, message",
    [
        ("nan", "row 1 (segment d/s/000000, frame 1, side left): column 'joints3d' holds NaN or inf"),
        ("inf_score", "row 0 (segment d/s/000000, frame 0, side left): infinite score"),
        ("side", "row 1 (segment d/s/000000, frame 1, side middle): unknown side 'middle'"),
        ("duplicate", "rows [0, 1] (segment d/s/000000, frame 0, side left): duplicate ground-truth rows"),
        ("frame", "row 1 (segment d/s/000000, frame 3, side left): frame 3 is outside 0…2 of its segment"),
        ("segment", "row 0 (segment d/x/000000, frame 0, side left): segment 'd/x/000000' is not in the cameras table"),
    ],
)
def test_each_bad_value_names_its_row(case, message):
    joints = [np.zeros((21, 3)), np.zeros((21, 3))]
    kwargs = {}
    if case == "nan":
        joints[1][4, 2] = np.nan
    if case == "inf_score":
        kwargs["score"] = [np.inf, 1.0]
    if case == "side":
        kwargs["side"] = ["left", "middle"]
    if case == "duplicate":
        kwargs["frame"] = [0, 0]
    if case == "frame":
        kwargs["frame"] = [0, 3]
    if case == "segment":
        kwargs["segment_id"] = ["d/x/000000", "d/s/000000"]
    table = hands(2, joints3d=joints, **kwargs)
    with pytest.raises(TableError) as err:
        tables.validate_hands(table, "gt.parquet", cameras=cams(), ground_truth=True)
    assert str(err.value).startswith("gt.parquet: ") and message in str(err.value)


def test_cameras_validation_names_the_segment():
    bad = cams().to_pylist()
    bad[0]["fx"] = -1.0
    with pytest.raises(TableError, match="segment 'd/s/000000' has invalid fx=-1.0"):
        tables.validate_cameras(tables.cameras_table(bad))
    with pytest.raises(TableError, match="appears more than once"):
        tables.validate_cameras(tables.cameras_table(cams().to_pylist() * 2))
