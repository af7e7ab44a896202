"""A root (or an input folder) that some node of the cluster does not see as the driver does is
refused before any work (pipeline/shared_root.py): first with a fake node reader, then on two
real Ray nodes of this machine, one of them in a mount namespace of its own with a tmpfs over the
root's parent, so that it cannot see the root the driver writes."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from helpers import REPO, run_cli

from pipeline import shared_root
from pipeline.errors import PipelineError

NODES = [{"node_id": "aaa", "address": "10.0.0.1"}, {"node_id": "bbb", "address": "10.0.0.2"}]


def reader(views: dict, calls: list | None = None):
    """A node reader whose node `id` looks through `views[id]`: "driver" (this file system),
    "blind" (no file under the root, no folder) or a dict {path: entries} of other folders."""

    def read(nodes, nonce_file, folders):
        if calls is not None:
            calls.append((nonce_file, folders, nonce_file is not None and Path(nonce_file).exists()))
        seen = {}
        for node in nodes:
            view = views[node["node_id"]]
            if view == "driver":
                seen[node["node_id"]] = shared_root.look(nonce_file, folders)
            elif view == "blind":
                seen[node["node_id"]] = {"nonce": None, "folders": {f: None for f in folders}}
            elif view == "error":
                seen[node["node_id"]] = {"error": "did not answer within 120 s"}
            elif view == "lost":
                seen[node["node_id"]] = {"lost": True}
            else:
                seen[node["node_id"]] = {"nonce": view.get("nonce"), "folders": view.get("folders", {})}
        return seen

    return read


def refusal(cfg, stages, nodes, read) -> str:
    try:
        shared_root.check(cfg, stages, nodes, read)
    except PipelineError as exc:
        return str(exc)
    return ""


def test_a_node_that_cannot_see_the_root_is_named_and_nothing_is_left_behind(tmp_path):
    root = tmp_path / "runs" / "paper"
    cfg = {"paths": {"root": str(root)}}
    calls = []
    message = refusal(cfg, ["decode"], NODES, reader({"aaa": "driver", "bbb": "blind"}, calls))
    assert "paths.root=" + str(root) + ": node 10.0.0.2 (node id bbb) cannot see the file the driver wrote" in message
    assert "node id aaa" not in message
    assert "paths.root=s3://bucket/prefix" in message and "default paths.root (runs/<name>" in message
    ((nonce_file, _, existed),) = calls
    assert existed and Path(nonce_file).parent == root  # the nonce was there while the nodes looked
    assert not (tmp_path / "runs").exists()  # ... and is gone, with the folders the check made


def test_every_node_seeing_the_root_passes_and_the_nonce_is_removed(tmp_path):
    root = tmp_path / "run"
    root.mkdir()
    (root / "kept").write_text("x")
    calls = []
    both = reader({"aaa": "driver", "bbb": "driver"}, calls)
    assert refusal({"paths": {"root": str(root)}}, ["decode"], NODES, both) == ""
    assert len(calls) == 1 and sorted(p.name for p in root.iterdir()) == ["kept"]


def test_a_node_reading_another_nonce_or_not_answering_is_refused(tmp_path):
    cfg = {"paths": {"root": str(tmp_path / "run")}}
    message = refusal(cfg, [], NODES, reader({"aaa": "driver", "bbb": {"nonce": "0" * 32}}))
    assert "node 10.0.0.2 (node id bbb) reads another nonce from the file the driver wrote there" in message
    message = refusal(cfg, [], NODES, reader({"aaa": "error", "bbb": "driver"}))
    assert "node 10.0.0.1 (node id aaa) could not be checked: did not answer within 120 s" in message


def test_a_node_lost_during_the_check_is_left_out_not_refused(tmp_path):
    # A preempted node is still listed alive for ~15 s: its check task fails, Ray then marks it
    # dead (ray_reader reports it "lost"), and the run goes on on the others, as after any lost node.
    cfg = {"paths": {"root": str(tmp_path / "run")}}
    assert refusal(cfg, [], NODES, reader({"aaa": "driver", "bbb": "lost"})) == ""
    message = refusal(cfg, [], NODES, reader({"aaa": "blind", "bbb": "lost"}))
    assert "node 10.0.0.1 (node id aaa) cannot see the file the driver wrote there" in message


def test_a_root_the_driver_cannot_write_is_refused_by_name(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    both = reader({"aaa": "driver", "bbb": "driver"})
    with pytest.raises(PipelineError, match=r"paths.root=.*/file/run: cannot write there"):
        shared_root.check({"paths": {"root": str(blocker / "run")}}, [], NODES, both)


def test_one_node_or_an_object_store_root_asks_no_node(tmp_path):
    calls = []
    read = reader({"aaa": "blind", "bbb": "blind"}, calls)
    assert refusal({"paths": {"root": str(tmp_path / "run")}}, ["decode"], NODES[:1], read) == ""
    assert refusal({"paths": {"root": "s3://lab/run"}}, ["decode"], NODES, read) == ""
    assert calls == [] and not (tmp_path / "run").exists()


def test_dataset_roots_and_the_backbone_must_list_alike_on_every_node_and_are_never_written(tmp_path):
    arctic, backbone = tmp_path / "arctic", tmp_path / "wan"
    for folder, entries in ((arctic, ("raw_seqs", "meta", "images")), (backbone, ("transformer", "vae"))):
        for entry in entries:
            (folder / entry).mkdir(parents=True)
    cfg = {
        "paths": {"root": "s3://lab/run", "datasets": {"arctic": str(arctic), "hot3d": None}},
        "dataset": {"parts": {"arctic": {"root": str(arctic)}, "hot3d": {"root": None}}},
        "backbone": {"path": str(backbone)},
    }
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    other = {"folders": {str(arctic): ["images", "raw_seqs"], str(backbone): None}}
    message = refusal(cfg, ["decode", "extract"], NODES, reader({"aaa": "driver", "bbb": other}))
    lacks = "node 10.0.0.2 (node id bbb) lists other entries than the driver (lacks meta)"
    assert f"paths.datasets.arctic={arctic}: {lacks}" in message
    assert f"backbone.path={backbone}: node 10.0.0.2 (node id bbb) has no such folder" in message
    assert "node id aaa" not in message
    # Only the stages that read them: no decode, no dataset check; no backbone stage, no backbone check.
    assert refusal(cfg, ["train_decoder", "predict"], NODES, reader({"aaa": "driver", "bbb": other})) == ""
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before


# --------------------------------------------------------------------------- two real nodes


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen, temp_dir: str) -> None:
    """Stop one `ray start --block` this test started: its process group, then any Ray process
    still running from its own temp dir (by pid: never another Ray on this machine)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if temp_dir.encode() in cmdline:
            try:
                os.kill(int(pid), signal.SIGKILL)
            except OSError:
                pass


def _unshare_works() -> bool:
    probe = subprocess.run(
        ["unshare", "--mount", "--propagation", "private", "sh", "-c", "mount -t tmpfs tmpfs /mnt"],
        capture_output=True,
    )
    return probe.returncode == 0


@pytest.mark.slow
def test_a_second_node_in_its_own_mount_namespace_is_refused_and_a_shared_root_passes(tmp_path):
    if not _unshare_works():
        pytest.skip("no mount namespaces here (unshare --mount needs root)")
    from vidihand.sources.clips import write_clip

    hidden = tmp_path / "hidden"  # a tmpfs covers it on the second node: its own empty folder there
    hidden.mkdir()
    inputs = tmp_path / "clips"
    write_clip(inputs / "v.mp4", 9, 64, 48, seed=0)
    port = _free_port()
    head_tmp, node_tmp = tempfile.mkdtemp(prefix="vh-h-"), tempfile.mkdtemp(prefix="vh-n-")
    env = dict(os.environ, PYTHONPATH=str(REPO), RAY_DISABLE_DOCKER_CPU_WARNING="1", RAY_USAGE_STATS_ENABLED="0")
    env.pop("RAY_ADDRESS", None)
    ray_bin = str(Path(sys.executable).with_name("ray"))
    common = ["--num-cpus=1", "--object-store-memory=100000000", "--node-ip-address=127.0.0.1", "--block"]
    head = subprocess.Popen(
        [ray_bin, "start", "--head", f"--port={port}", f"--temp-dir={head_tmp}", "--include-dashboard=false", *common],
        env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    node = None
    try:
        import ray

        address = f"127.0.0.1:{port}"
        deadline = time.time() + 300
        while True:  # the head answers
            try:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
                break
            except Exception:
                assert time.time() < deadline and head.poll() is None, "the Ray head did not start"
                time.sleep(2)
        start = f"ray start --address={address} --temp-dir={node_tmp} {' '.join(common)}"
        node = subprocess.Popen(
            ["unshare", "--mount", "--propagation", "private", "sh", "-c",
             f"mount -t tmpfs tmpfs {hidden} && exec {ray_bin} {start.removeprefix('ray ')}"],
            env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        while len([n for n in ray.nodes() if n["Alive"]]) < 2:
            assert time.time() < deadline and node.poll() is None, "the second node did not join"
            time.sleep(2)
        second = next(n["NodeID"] for n in ray.nodes() if n["Alive"] and "node:__internal_head__" not in n["Resources"])
        head_id = next(n["NodeID"] for n in ray.nodes() if n["Alive"] and n["NodeID"] != second)
        ray.shutdown()

        common_args = [
            "stage=decode",
            "dataset=video",
            f"dataset.kwargs.inputs=[{inputs}]",
            "dataset.segment.num_frames=9",
            "dataset.preprocess.height=48",
            f"ray.address={address}",
        ]
        unseen = hidden / "run"
        refused = run_cli("run", f"paths.root={unseen}", *common_args)
        assert refused.returncode == 2, refused.stderr
        assert f"(node id {second}) cannot see the file the driver wrote there" in refused.stderr, refused.stderr
        assert head_id not in refused.stderr and "paths.root=s3://" in refused.stderr, refused.stderr
        assert sorted(p.name for p in unseen.iterdir()) == ["logs"]  # Hydra's own log folder: nothing else

        seen = tmp_path / "shared" / "run"  # outside the tmpfs: both nodes see it
        passed = run_cli("run", f"paths.root={seen}", *common_args)
        assert passed.returncode == 0, passed.stderr
        assert (seen / "segments").is_dir() and not list(seen.glob(".vidihand-shared-check-*"))
    finally:
        if ray.is_initialized():
            ray.shutdown()
        if node is not None:
            _stop(node, node_tmp)
        _stop(head, head_tmp)
        shutil.rmtree(node_tmp, ignore_errors=True)
        shutil.rmtree(head_tmp, ignore_errors=True)


# --------------------------------------------------------------------------- the presets on a bucket


@pytest.mark.parametrize("runs", [None, "s3://bucket/x"])
def test_every_ablation_reads_stage_1b_from_the_tree_the_main_run_writes(runs):
    """`extract.vace_checkpoint` follows the main run's root (`paths.main_root`, under `paths.runs`):
    moving the run trees to a bucket (`paths.runs=s3://…`) moves the ablations' trees and the
    checkpoint they read with them, never leaving a relative `runs/…` path behind."""
    from omegaconf import OmegaConf

    from pipeline.config import compose_config
    from pipeline.paths import register_resolvers

    register_resolvers()
    moved = [f"paths.runs={runs}"] if runs else []
    models = ["hand_model.path=/models/mano", "backbone.path=/models/Wan2.1-VACE-1.3B-diffusers"]
    main = compose_config(["experiment=vidihand_paper", *moved, *models])
    main_root = OmegaConf.select(main, "paths.root")
    assert main_root == f"{runs or 'runs'}/vidihand_paper"
    presets = sorted(p.stem for p in (REPO / "conf" / "experiment").glob("ablation_*.yaml"))
    assert len(presets) == 5
    for preset in presets:
        cfg = compose_config([f"experiment={preset}", "ablation=none", *moved, *models])
        assert OmegaConf.select(cfg, "extract.vace_checkpoint") == f"{main_root}/finetune/mesh/vace.safetensors"
        assert OmegaConf.select(cfg, "paths.root").startswith(f"{runs or 'runs'}/ablation_arctic"), preset
        assert OmegaConf.select(cfg, "data.cache_dir") == "feature-cache", preset
    elsewhere = compose_config(["experiment=ablation_decoder", "paths.main_root=s3://other/main", *models])
    assert OmegaConf.select(elsewhere, "extract.vace_checkpoint") == "s3://other/main/finetune/mesh/vace.safetensors"
