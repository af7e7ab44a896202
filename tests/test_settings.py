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
        ("storage.scratch_dir=s3://lab/tmp", "storage.scratch_dir=s3://lab/tmp: must be a folder on each node's local"),
        ("storage.scratch_dir=[a]", "storage.scratch_dir=['a']: allowed: null or a folder"),
        ("storage.stage_limit_gb=0", "storage.stage_limit_gb=0: allowed: null or a positive number of GB"),
        ("storage.stage_limit_gb=lots", "storage.stage_limit_gb='lots': allowed: null or a positive number"),
        ("storage.stage_limit_gb=true", "storage.stage_limit_gb=true: allowed: null or a positive number"),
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


def test_scratch_keys_become_the_variables_every_worker_reads_and_null_leaves_each_node_its_own(tmp_path):
    from pipeline.runtime import worker_env_vars
    from pipeline.settings import storage_env

    assert storage_env(load_config([])) == {}  # the defaults: nothing set, each node's own variables hold
    cfg = load_config([f"storage.scratch_dir={tmp_path}/scratch", "storage.stage_limit_gb=2.5"])
    env = storage_env(cfg)
    assert env == {"VIDIHAND_SCRATCH": f"{tmp_path}/scratch", "VIDIHAND_STAGE_LIMIT_GB": "2.5"}
    driver = {"VIDIHAND_SCRATCH": "/driver/disk", "VIDIHAND_STAGE_LIMIT_GB": "9", "VIDIHAND_X": "1"}
    driver |= {"AWS_ENDPOINT_URL": "http://127.0.0.1:9", "AWS_SECRET_ACCESS_KEY": "secret"}
    # the driver's own node-local variables (and its credentials) are not sent to a joined cluster's workers
    assert worker_env_vars(driver) == {"VIDIHAND_X": "1", "AWS_ENDPOINT_URL": "http://127.0.0.1:9"}
    # the config's keys are; ray.runtime_env.env_vars still has the last word
    sent = worker_env_vars(driver, env, {"VIDIHAND_STAGE_LIMIT_GB": "7"})
    assert sent["VIDIHAND_SCRATCH"] == f"{tmp_path}/scratch" and sent["VIDIHAND_STAGE_LIMIT_GB"] == "7"
    # a relative scratch_dir is the driver's folder, as every path option; a relative data.cache_dir is
    # left for each node to resolve under its own scratch (cache_schema/node_cache.py)
    cfg = load_config(["storage.scratch_dir=rel/scratch", "data.cache_dir=feature-cache"])
    assert cfg["storage"]["scratch_dir"].startswith("/") and cfg["data"]["cache_dir"] == "feature-cache"


def test_scratch_and_stage_limit_follow_the_environment_the_keys_set(tmp_path, monkeypatch):
    from cache_schema.node_cache import node_cache_folder
    from cache_schema.storage import StorageError, scratch_root, stage_limit_bytes

    monkeypatch.delenv("VIDIHAND_SCRATCH", raising=False)
    monkeypatch.delenv("VIDIHAND_STAGE_LIMIT_GB", raising=False)
    assert scratch_root().name == "vidihand-scratch" and stage_limit_bytes() == 50 * 10**9
    monkeypatch.setenv("VIDIHAND_SCRATCH", str(tmp_path / "node-a"))
    monkeypatch.setenv("VIDIHAND_STAGE_LIMIT_GB", "0.5")
    assert scratch_root() == tmp_path / "node-a" and stage_limit_bytes() == 5 * 10**8
    assert node_cache_folder("feature-cache") == tmp_path / "node-a" / "feature-cache"
    assert node_cache_folder(tmp_path / "abs") == tmp_path / "abs"
    monkeypatch.setenv("VIDIHAND_STAGE_LIMIT_GB", "-3")
    with pytest.raises(StorageError, match=r"VIDIHAND_STAGE_LIMIT_GB='-3': must be a positive number of GB"):
        stage_limit_bytes()
