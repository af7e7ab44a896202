"""The sweep's planning, records and display (pipeline/sweep/), without Ray: which sweeps are
refused, how each job is labelled, sized and launched, what `status` prints from sweep.json."""

from __future__ import annotations

import json
import socket
import time

import pytest
from helpers import run_cli

from cache_schema.layout import UPSTREAM_REF, RunLayout, write_upstream_owner
from cache_schema.storage import location
from pipeline import sweep
from pipeline.errors import PipelineError
from pipeline.runtime import ClusterInfo


def cfg_of(root, tap="L15_s7", **over):
    cfg = {
        "paths": {"root": str(root)},
        "stage": "all",
        "dataset": {"name": "synthetic"},
        "backbone": {"default_taps": ["L15_s7"]},
        "extract": {"taps": ["L15_s7"], "num_actors": 1},
        "decoder": {"tap": tap, "train": {"steps": 30}, "model": {"fusion": True}},
        "train_decoder": {"num_workers": 2, "cpus_per_worker": 1, "use_gpu": False},
        "predict": {"num_actors": 1, "num_cpus": 1, "num_gpus": 0},
        "hand_model": {"path": str(root / "hand_model")},
        "ray": {"address": None},
        "sweep": {"max_concurrent": None, "poll_s": 1.0},
    }
    for dotted, value in over.items():
        node = cfg
        *parents, last = dotted.split("__")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return cfg


def jobs_for(tmp_path, entries):
    return sweep.plan_jobs(entries, tmp_path / "multirun")


def test_jobs_are_labelled_by_what_they_sweep_and_sized_by_their_workers(tmp_path):
    entries = [
        (["paths.root=r", "decoder.tap=L8_s7"], cfg_of(tmp_path, "L8_s7")),
        (["paths.root=r", "decoder.tap=L15_s7"], cfg_of(tmp_path, "L15_s7", train_decoder__use_gpu=True)),
    ]
    jobs = jobs_for(tmp_path, entries)
    assert [j.label for j in jobs] == ["decoder.tap=L8_s7", "decoder.tap=L15_s7"]
    assert [(j.cpus, j.gpus) for j in jobs] == [(2.0, 0.0), (2.0, 2.0)]
    assert jobs[0].steps == 30 and jobs[1].log_dir == tmp_path / "multirun" / "1"
    sweep.check_jobs(jobs)  # two taps of one run tree: nothing shared is written twice
    assert sweep.sweep_taps(jobs) == {tmp_path: ["L15_s7", "L8_s7"]}


def test_two_jobs_writing_one_decoder_are_refused(tmp_path):
    entries = [
        (["decoder.model.fusion=true"], cfg_of(tmp_path)),
        (["decoder.model.fusion=false"], cfg_of(tmp_path, decoder__model__fusion=False)),
    ]
    with pytest.raises(PipelineError, match=r"jobs #0 \(decoder.model.fusion=true\) and #1 .* would both write"):
        sweep.check_jobs(jobs_for(tmp_path, entries))
    # Each variant in a run tree of its own is fine.
    entries[1][1]["paths"]["root"] = str(tmp_path / "other")
    sweep.check_jobs(jobs_for(tmp_path, entries))


def test_jobs_of_one_tree_that_change_its_upstream_are_refused(tmp_path):
    entries = [
        (["backbone.random_init=false", "decoder.tap=L8_s7"], cfg_of(tmp_path, "L8_s7")),
        (["backbone.random_init=true", "decoder.tap=L15_s7"], cfg_of(tmp_path, backbone__random_init=True)),
    ]
    with pytest.raises(PipelineError, match=r"share paths.root=.* but differ in backbone.random_init"):
        sweep.check_jobs(jobs_for(tmp_path, entries))


def test_a_job_process_gets_the_sweeps_cluster_and_only_its_own_faults(tmp_path):
    command = sweep.job_command(["a=1", "ray.address=x", "hydra.run.dir=y", "b=2"], "1.2.3.4:5", tmp_path)
    assert command[1:] == ["-m", "pipeline", "run", "a=1", "b=2", "ray.address=1.2.3.4:5", f"hydra.run.dir={tmp_path}"]
    overrides = ["decoder.tap=L8_s7", "+faults.crash_at_step=4", "+faults.sweep_jobs=[1]"]
    entries = [(overrides, cfg_of(tmp_path, faults={"crash_at_step": 4, "sweep_jobs": [1]})) for _ in range(2)]
    jobs = jobs_for(tmp_path, entries)
    assert sweep.job_overrides(jobs[0]) == ["decoder.tap=L8_s7"]
    assert sweep.job_overrides(jobs[1]) == ["decoder.tap=L8_s7", "+faults.crash_at_step=4"]


@pytest.fixture(params=["local", "s3"])
def runs(request, tmp_path):
    """The folder of a sweep's run trees: on a disk, or a prefix of a bucket on moto's server."""
    if request.param == "local":
        return tmp_path / "runs"
    return location(f"s3://{request.getfixturevalue('s3_bucket')}/lab/runs")


def test_trees_with_one_upstream_share_it_by_a_reference_object(runs, tmp_path):
    a, b = runs / "ablate_none", runs / "ablate_no_fusion"
    entries = [
        (["ablation=none"], cfg_of(a, ablation_name="none")),
        (["ablation=no_fusion"], cfg_of(b, ablation_name="no_fusion", decoder__model__fusion=False)),
    ]
    jobs = jobs_for(tmp_path, entries)
    sweep.check_jobs(jobs)
    assert sweep.share_upstream(jobs) == {a: a, b: a}
    # one object in b, naming a as its sibling: no links, and the whole runs folder may move
    assert sorted(p.name for p in b.iterdir()) == [UPSTREAM_REF]
    assert json.loads((b / UPSTREAM_REF).read_text()) == {"owner": "ablate_none"}
    assert not (a / UPSTREAM_REF).exists()
    layout = RunLayout.of(entries[1][1])
    for name in ("segments", "targets", "latents", "finetune", "features"):
        assert getattr(layout, name) == a / name, name
    assert layout.decoder("L15_s7") == b / "decoders" / "L15_s7" and layout.evaluation("L15_s7").parent.parent == b
    assert RunLayout.of(entries[0][1]).features == a / "features"
    sweep.write_records(jobs, tmp_path / "multirun", time.time(), "running", ClusterInfo())  # sweep.json per tree
    assert sweep.status_lines(b)[0].startswith("sweep (running, multirun): 0/2 done, 0 running, 2 queued")
    # a second sweep over the same trees keeps the reference (and b builds no upstream of its own)
    assert sweep.share_upstream(jobs_for(tmp_path, entries)) == {a: a, b: a}
    assert json.loads((b / UPSTREAM_REF).read_text()) == {"owner": "ablate_none"}
    # A tree holding an upstream folder of its own keeps its own, and gets no reference.
    c = runs / "own"
    (c / "segments").mkdir(parents=True, exist_ok=True)
    (c / "segments" / "artifact.json").write_text("{}")
    own = jobs_for(tmp_path, [entries[0], (["x"], cfg_of(c))])
    assert sweep.share_upstream(own)[c] == c and not (c / UPSTREAM_REF).exists()
    assert RunLayout.of(cfg_of(c)).features == c / "features"


def test_a_reference_to_a_tree_elsewhere_is_absolute_and_a_damaged_one_is_named(tmp_path):
    mine, theirs = tmp_path / "a" / "tree", tmp_path / "b" / "owner"
    write_upstream_owner(mine, theirs)
    assert json.loads((mine / UPSTREAM_REF).read_text()) == {"owner": str(theirs.resolve())}
    assert RunLayout.of({"paths": {"root": str(mine)}}).segments == theirs.resolve() / "segments"
    (mine / UPSTREAM_REF).write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"upstream\.json: not an upstream reference .*delete it"):
        RunLayout.of({"paths": {"root": str(mine)}})


def test_progress_and_status_lines(tmp_path):
    jobs = jobs_for(tmp_path, [([f"decoder.tap={t}"], cfg_of(tmp_path, t)) for t in ("L8_s7", "L15_s7", "L22_s7")])
    jobs[0].state, jobs[1].state = "done", "running"
    jobs[1].step, jobs[1].history = 20, [(100.0, 10), (110.0, 20)]  # 1 step/s, 10 to go
    lines = sweep.progress_lines(jobs)
    assert lines[0] == "sweep: 1/3 done, 1 running, 1 queued, 0 failed"
    assert lines[1] == "  #1 decoder.tap=L15_s7: step 20/30 ETA 0:00:10"

    cluster = ClusterInfo()
    sweep.write_records(jobs, tmp_path / "multirun", time.time(), "running", cluster)
    body = json.loads((tmp_path / "sweep.json").read_text())
    assert body["counts"] == {"done": 1, "skipped": 0, "running": 1, "queued": 1, "failed": 0}
    assert body["jobs"][1]["eta_s"] == pytest.approx(10.0)
    status = sweep.status_lines(tmp_path)
    assert status[0].startswith("sweep (running, multirun): 1/3 done, 1 running, 1 queued, 0 failed")
    assert status[2] == "  #1 decoder.tap=L15_s7: running, step 20/30 ETA 0:00:10"
    # The driver is gone: the record says so, and how to resume.
    body["driver"] = {"host": socket.gethostname(), "pid": 2**22 + 17}
    (tmp_path / "sweep.json").write_text(json.dumps(body))
    assert "interrupted (its driver is gone" in sweep.status_lines(tmp_path)[0]
    (tmp_path / "sweep.json").write_text("{torn")
    with pytest.raises(PipelineError, match="unreadable sweep record"):
        sweep.status_lines(tmp_path)


def test_bad_sweep_settings_are_named(tmp_path):
    jobs = jobs_for(tmp_path, [([], cfg_of(tmp_path, sweep={"max_concurrent": 0, "poll_s": 1.0}))])
    with pytest.raises(PipelineError, match=r"sweep.max_concurrent=0 is out of range"):
        sweep.sweep_settings(jobs)


def test_sweeper_params_reach_the_sweep_and_a_colliding_sweep_is_refused_before_any_work(tmp_path):
    # Axes in `hydra.sweeper.params` of a preset expand like command-line ones: two variants of
    # one tap in one run tree would write one decoder, so the sweep stops before Ray or any stage.
    presets = tmp_path / "conf" / "preset"
    presets.mkdir(parents=True)
    (presets / "fusion.yaml").write_text(
        "# @package _global_\nhydra:\n  sweeper:\n    params:\n      decoder.model.fusion: true,false\n"
    )
    root = tmp_path / "run"
    refused = run_cli(
        "run", "-m", "-cd", str(tmp_path / "conf"), "+preset=fusion", f"paths.root={root}", "ray.address=null"
    )
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert "jobs #0 (decoder.model.fusion=True) and #1 (decoder.model.fusion=False) would both write" in refused.stderr
    assert not (root / "segments").exists() and not (root / "sweep.json").exists()
