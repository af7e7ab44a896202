"""Config values are validated once, before any stage: exit 2 naming the key, the value and what is allowed."""

from __future__ import annotations

import pytest
from helpers import run_cli

from pipeline.config import load_config
from pipeline.settings import problems, validate
from pipeline.stage import PipelineError
from vidihand.sources.clips import write_clip
from vidihand.sources.video import VideoSource

VIDEO = ["dataset=video", "dataset.kwargs.inputs=[clips]"]


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("dataset.segment.num_frames=abc", "dataset.segment.num_frames='abc' is not an integer"),
        ("dataset.segment.num_frames=[17]", "dataset.segment.num_frames=[17] is not an integer"),
        ("dataset.segment.num_frames=null", "dataset.segment.num_frames=null is not an integer"),
        ("dataset.segment.num_frames=17.5", "dataset.segment.num_frames=17.5 is not an integer"),
        ("dataset.segment.num_frames=true", "dataset.segment.num_frames=true is not an integer"),
        ("dataset.segment.num_frames=0", "dataset.segment.num_frames=0 is out of range; allowed: an integer from 1"),
        ("dataset.preprocess.pad_multiple=0", "dataset.preprocess.pad_multiple=0 is out of range"),
        ("dataset.preprocess.height=100000", "dataset.preprocess.height=100000 is out of range; allowed: an integer"),
        ("decode.max_segments_per_item=0", "decode.max_segments_per_item=0 is out of range"),
        ("lock_stale_after_s=abc", "lock_stale_after_s='abc' is not a number; allowed: a number of seconds"),
        ("lock_stale_after_s=-1", "lock_stale_after_s=-1 is out of range"),
        ("lock_stale_after_s=2", "lock_stale_after_s=2 is out of range; allowed: a number of seconds, at least 30"),
        ("allow_partial_upstream=perhaps", "allow_partial_upstream='perhaps' is not a yes/no value"),
        ("dataset.kwargs.inputs=[]", "dataset.kwargs.inputs=[]: allowed: a non-empty list of files or folders"),
        ("paths.root=ftp://lab/vidihand", "paths.root: ftp://lab/vidihand: unsupported storage scheme 'ftp'"),
        ("paths.root=s3://", "paths.root: s3://: names no bucket; write s3://bucket/prefix"),
        ("data.cache_dir=s3://lab/cache", "data.cache_dir=s3://lab/cache: must be a folder on each node's local"),
    ],
)
def test_each_bad_value_is_named_with_what_is_allowed(override, expected):
    """(An object-store paths.root is a good value: the stages that cannot run there refuse by name.)"""
    found = problems(load_config([*VIDEO, override]))
    assert len(found) == 1 and found[0].startswith(expected), found


def test_an_unset_mandatory_input_is_named():
    with pytest.raises(PipelineError, match=r"dataset\.kwargs\.inputs is not set"):
        validate(load_config(["dataset=video"]))


def test_the_shipped_configs_are_valid():
    for overrides in ([], VIDEO, ["dataset=arctic"], ["dataset=synthetic_large"], ["dataset=demo_video"]):
        assert problems(load_config(overrides)) == [], overrides


def test_bad_values_exit_2_without_a_traceback(tmp_path):
    for command in ("run", "status"):
        result = run_cli(
            command,
            "stage=decode",
            "dataset=video",
            f"dataset.kwargs.inputs=[{tmp_path}]",
            "dataset.segment.num_frames=17.5",
            "dataset.preprocess.pad_multiple=0",
            "lock_stale_after_s=abc",
            f"paths.root={tmp_path / 'run'}",
        )
        assert result.returncode == 2, (command, result.stderr)
        assert "Traceback" not in result.stderr
        for key in ("dataset.segment.num_frames=17.5", "dataset.preprocess.pad_multiple=0", "lock_stale_after_s="):
            assert key in result.stderr, (command, key, result.stderr)
    unset = run_cli("run", "stage=decode", "dataset=video", f"paths.root={tmp_path / 'run'}")
    assert unset.returncode == 2 and "dataset.kwargs.inputs is not set" in unset.stderr, unset.stderr
    assert not (tmp_path / "run" / "segments").exists()


def test_an_input_without_a_usable_name_fails_alone(tmp_path):
    write_clip(tmp_path / "_.mp4", 9, 64, 48, seed=0)
    write_clip(tmp_path / "good.mp4", 9, 64, 48, seed=1)
    infos = {i.sequence: i for i in VideoSource([str(tmp_path)]).sequences()}
    good = infos.pop("good")
    assert not good.problem and good.num_frames == 9
    (bad,) = infos.values()
    assert "_.mp4" in bad.problem and "rename it" in bad.problem


def test_node_cache_settings_and_an_object_store_root_logs_locally():
    from pipeline.paths import log_root
    from stages.common import node_cache_settings

    assert node_cache_settings(load_config([])) is None  # off by default
    cfg = load_config(["data.cache_dir=/scratch/vidihand", "data.cache_limit_gb=2.5", "data.cache_prefetch=3"])
    assert node_cache_settings(cfg) == {"cache_dir": "/scratch/vidihand", "limit_bytes": 2_500_000_000, "depth": 3}
    with pytest.raises(PipelineError, match="data.cache_limit_gb=0: must be a positive number"):
        node_cache_settings(load_config(["data.cache_dir=/scratch", "data.cache_limit_gb=0"]))
    assert log_root("/data/runs/x") == "/data/runs/x"
    assert log_root("s3://lab/vidihand/arctic") == "logs-of/s3/lab/vidihand/arctic"
