"""Every node of the cluster sees the run tree and the inputs the driver sees, or the run is refused.

A plain-path `paths.root` (the presets' default `runs/<name>`) on a cluster whose nodes do not
share a file system splits silently: each node writes its own items and completion records into
its own folder, and the driver's view is incomplete. So, before any stage runs on a cluster of
several nodes, the driver writes a nonce file under `paths.root` and a task pinned to every alive
node reads it back; a node that cannot see it, or reads another nonce, stops the run (exit 2)
naming the node. Dataset roots the job decodes and `backbone.path` get the same check read-only:
the folder must exist and list the same top-level entries on every node as on the driver (nothing
is ever written into a dataset). An object-store root (`s3://…`) is shared by construction and
is not checked; a one-node cluster (a laptop) is not checked at all.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path

from pipeline.errors import PipelineError

NONCE_PREFIX = ".vidihand-shared-check-"
# Stages that read the backbone folder (its weights), and the stage that reads the datasets.
BACKBONE_STAGES = ("encode", "finetune", "extract", "infer")
DATASET_STAGES = ("decode",)
REMEDY = (
    "Every node must see the same files: use a path on a file system every node mounts at the same "
    "place, or a bucket (paths.root=s3://bucket/prefix, gs://…, az://…: docs/object_storage.md). The "
    "presets' default paths.root (runs/<name>, a folder on the driver's disk) is such a plain path: on "
    "a cluster without a shared file system give paths.root=s3://… (docs/cluster.md)"
)

# node id -> what that node saw: {"nonce": text or None, "folders": {path: sorted entries or None}}
# or {"error": why the node could not be asked}
NodeReader = Callable[[list[dict], str, list[str]], dict[str, dict]]


def plain_path(value) -> str | None:
    """`value` as a local path, or None when it is not one (unset, `???`, an object-store URL)."""
    if not isinstance(value, str) or not value.strip() or value == "???":
        return None
    if value.startswith("file://"):
        return value[len("file://") :]
    return None if "://" in value else value


def _dataset_roots(cfg: dict) -> list[tuple[str, str]]:
    """(key, folder) of every plain-path dataset root, named as the user gave it where possible."""
    ds = cfg.get("dataset") or {}
    parts = ds.get("parts") if isinstance(ds.get("parts"), dict) and ds.get("parts") else {None: ds}
    given = {}
    for name, value in ((cfg.get("paths") or {}).get("datasets") or {}).items():
        if plain_path(value):
            given[os.path.abspath(plain_path(value))] = f"paths.datasets.{name}"
    found = []
    for name, part in parts.items():
        root = plain_path(part.get("root")) if isinstance(part, dict) else None
        if root:
            key = given.get(os.path.abspath(root), f"dataset.parts.{name}.root" if name else "dataset.root")
            found.append((key, root))
    return found


def checked_folders(cfg: dict, stage_names) -> list[tuple[str, str]]:
    """(key, folder) of the inputs the job's stages read that every node must see alike: the dataset
    roots when it decodes, `backbone.path` when a stage loads the backbone. Only plain paths that
    are folders on the driver (a missing one is the stages' own input check's to name)."""
    names = set(stage_names)
    found = _dataset_roots(cfg) if names & set(DATASET_STAGES) else []
    backbone = plain_path((cfg.get("backbone") or {}).get("path"))
    if backbone and names & set(BACKBONE_STAGES):
        found.append(("backbone.path", backbone))
    unique = {}
    for key, folder in found:
        unique.setdefault(os.path.abspath(folder), key)
    return [(key, folder) for folder, key in unique.items() if os.path.isdir(folder)]


def look(nonce_file: str | None, folders: list[str]) -> dict:
    """On one node: the nonce file's text (None if this node has no such file) and each folder's
    sorted top-level entries (None if it is not a folder here). Reads only."""
    nonce = None
    if nonce_file is not None:
        try:
            nonce = Path(nonce_file).read_text()
        except OSError:
            nonce = None
    listed = {}
    for folder in folders:
        try:
            listed[folder] = sorted(os.listdir(folder))
        except OSError:
            listed[folder] = None
    return {"nonce": nonce, "folders": listed}


def ray_reader(timeout_s: float = 120.0) -> NodeReader:
    """A NodeReader running `look` as a Ray task pinned to each node (no CPU asked: it runs beside
    whatever the node is doing). A node that does not answer within `timeout_s` is reported."""

    def read(nodes: list[dict], nonce_file: str | None, folders: list[str]) -> dict[str, dict]:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        task = ray.remote(look)
        refs = {
            n["node_id"]: task.options(
                num_cpus=0, max_retries=0, scheduling_strategy=NodeAffinitySchedulingStrategy(n["node_id"], soft=False)
            ).remote(nonce_file, folders)
            for n in nodes
        }
        ready, _ = ray.wait(list(refs.values()), num_returns=len(refs), timeout=timeout_s)
        seen = {}
        for node, ref in refs.items():
            if ref not in ready:
                ray.cancel(ref, force=True)
                seen[node] = {"error": f"did not answer within {timeout_s:g} s"}
                continue
            try:
                seen[node] = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 — the node could not run the check: named below
                seen[node] = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
        failed = {node for node, got in seen.items() if "error" in got}
        for node in _lost_since(failed, patience_s=30.0):
            seen[node] = {"lost": True}
        return seen

    return read


def _lost_since(nodes: set[str], patience_s: float) -> set[str]:
    """Those of `nodes` that Ray marks dead within `patience_s`. A node lost just before the
    check (a preempted worker) is still listed alive until Ray's health check gives up on it
    (~15 s): its task fails, and it is no member of the cluster the run will use, not a node that
    sees other files."""
    import time

    import ray

    deadline = time.monotonic() + patience_s
    while nodes:
        alive = {n["NodeID"] for n in ray.nodes() if n.get("Alive")}
        lost = nodes - alive
        if lost or time.monotonic() >= deadline:
            return lost
        time.sleep(1.0)
    return set()


def alive_nodes() -> list[dict]:
    """The cluster's alive nodes as {node_id, address} (Ray must be initialised)."""
    import ray

    return [{"node_id": n["NodeID"], "address": n.get("NodeManagerAddress")} for n in ray.nodes() if n.get("Alive")]


def _write_nonce(root: Path) -> tuple[Path, list[Path]]:
    """Write a fresh nonce file under `root` (creating the folder if needed); returns the file and
    the folders this created, for `_remove_nonce`."""
    created = []
    for folder in [root, *root.parents]:
        if folder.exists():
            break
        created.append(folder)
    root.mkdir(parents=True, exist_ok=True)
    nonce = uuid.uuid4().hex
    path = root / f"{NONCE_PREFIX}{nonce}"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        os.write(fd, nonce.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    return path, created


def _remove_nonce(path: Path, created: list[Path]) -> None:
    path.unlink(missing_ok=True)
    for folder in created:  # innermost first; only folders this check made, and only while empty
        try:
            folder.rmdir()
        except OSError:
            break


def _name(node: dict) -> str:
    return f"node {node.get('address') or '?'} (node id {node['node_id']})"


def problems(cfg: dict, stage_names, nodes: list[dict], reader: NodeReader) -> list[str]:
    """What some node does not see as the driver does: `paths.root` (by a nonce written there and
    removed afterwards) and the job's plain-path input folders (by their listings). Empty when
    every node agrees, when the cluster has one node, or when nothing is a plain path."""
    if len(nodes) < 2:
        return []
    raw_root = (cfg.get("paths") or {}).get("root")
    root = plain_path(raw_root)
    folders = checked_folders(cfg, stage_names)
    if root is None and not folders:
        return []
    expected = {folder: sorted(os.listdir(folder)) for _, folder in folders}
    try:
        nonce_file, created = _write_nonce(Path(root)) if root is not None else (None, [])
    except OSError as exc:  # a root the driver cannot write: no stage could either
        raise PipelineError(f"paths.root={raw_root}: cannot write there ({exc}); nothing was run") from None
    try:
        nonce = nonce_file.read_text() if nonce_file is not None else None
        seen = reader(nodes, str(nonce_file) if nonce_file is not None else None, list(expected))
    finally:
        if nonce_file is not None:
            _remove_nonce(nonce_file, created)
    found = []
    for node in nodes:
        got = seen.get(node["node_id"]) or {"error": "gave no answer"}
        if got.get("lost"):  # died during the check: the run goes on without it, as with any lost node
            continue
        if "error" in got:
            found.append(f"{_name(node)} could not be checked: {got['error']}")
            continue
        if nonce_file is not None and got.get("nonce") != nonce:
            why = "cannot see" if got.get("nonce") is None else "reads another nonce from"
            found.append(
                f"paths.root={raw_root}: {_name(node)} {why} the file the driver wrote there "
                f"({nonce_file.name}): that node does not share this run tree"
            )
        for key, folder in folders:
            listed = (got.get("folders") or {}).get(folder)
            if listed is None:
                found.append(f"{key}={folder}: {_name(node)} has no such folder")
            elif listed != expected[folder]:
                missing = sorted(set(expected[folder]) - set(listed))
                extra = sorted(set(listed) - set(expected[folder]))
                diff = "; ".join(
                    part
                    for part in (
                        f"lacks {', '.join(missing[:5])}{' …' if len(missing) > 5 else ''}" if missing else "",
                        f"has {', '.join(extra[:5])}{' …' if len(extra) > 5 else ''} besides" if extra else "",
                    )
                    if part
                )
                found.append(f"{key}={folder}: {_name(node)} lists other entries than the driver ({diff})")
    return found


def check(cfg: dict, stage_names, nodes: list[dict], reader: NodeReader) -> None:
    """Raise PipelineError (exit 2) naming every node that does not see the run's files as the driver does."""
    found = problems(cfg, stage_names, nodes, reader)
    if found:
        raise PipelineError(
            "the nodes of the Ray cluster do not share this run's files (nothing was run):\n  "
            + "\n  ".join(found)
            + f"\n{REMEDY}"
        )
