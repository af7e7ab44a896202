"""Inputs on a bucket, item by item (#33 part 1): the four dataset sources, the backbone folder and
the MANO pair read from moto's S3 server (tests/s3server.py) through the storage layer.

Each source's own fixture writer (tests/test_source_*.py) writes a small release on disk; it is
uploaded whole, and the same source is built once on the folder and once on the `s3://` prefix.
What is asserted, through the counting proxy in front of the server (`faulty`'s `log`):
- the sequence list (the driver's plan) is the disk's, read by listings and ranged reads of headers:
  no video or tar is ever fetched whole by the driver;
- one sequence's frames, intrinsics and hands are the disk's, to the byte, and every object the item
  touched is that sequence's own (or the release's shared metadata), with the bytes read bounded by
  the size of those objects; nothing is left on scratch afterwards;
- a layout with a part missing gets the message a disk gets, with the URL unmangled.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from cache_schema.storage import ObjectPath, forget_blocks, stage_tree, upload_tree

GETS = ("GET", "ranged GET")


@pytest.fixture
def scratch(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "scratch"
    monkeypatch.setenv("VIDIHAND_SCRATCH", str(folder))
    monkeypatch.setenv("VIDIHAND_CACHE", str(tmp_path / "cache"))  # EgoDex's probe cache, the hash cache
    return folder


def upload(folder: Path, bucket: str, name: str) -> str:
    url = f"s3://{bucket}/{name}"
    upload_tree(folder, url)
    return url


def requests_since(proxy, mark: int, bucket: str) -> list[tuple[str, str, int]]:
    """(kind, key under the bucket, body bytes) of the requests after `mark`."""
    prefix = f"/{bucket}/"
    return [(kind, path[len(prefix) :], size) for kind, path, size in proxy.log[mark:] if path.startswith(prefix)]


def read_sequence(source, info, part):
    """One of an item's reads: every frame, every hand annotation (as arrays), or the intrinsics."""
    if part == source.read_frames:
        return [np.asarray(f).copy() for f in source.read_frames(info)]
    if part == source.read_hands:
        fields = ("joints3d", "vertices", "global_orient", "hand_pose")
        return [(h.frame, h.side, *(np.asarray(getattr(h, k)) for k in fields)) for h in source.read_hands(info)]
    return source.intrinsics(info)


def assert_same(local: tuple, remote: tuple) -> None:
    frames, hands, k = local
    assert len(remote[0]) == len(frames) > 0
    assert all(a.dtype == b.dtype and a.tobytes() == b.tobytes() for a, b in zip(frames, remote[0]))
    assert len(remote[1]) == len(hands)
    for a, b in zip(hands, remote[1]):
        assert a[:2] == b[:2]
        assert all(x.tobytes() == y.tobytes() for x, y in zip(a[2:], b[2:]))
    assert remote[2] == k


def check_bucket_source(make, data: Path, bucket: str, proxy, scratch: Path, owns, whole_ok=()) -> dict:
    """Build the source on `data` and on its upload; compare the plan and one item per sequence.
    `owns(info, key)`: whether the item of `info` may read `key` (its own or shared metadata);
    `whole_ok`: suffixes the driver may GET whole (labels, not videos). Returns per-item costs."""
    url = upload(data, bucket, "release")
    local, remote = make(str(data)), make(url)
    mark = len(proxy.log)
    infos_local, infos_remote = local.sequences(), remote.sequences()
    assert infos_remote == infos_local  # names, splits, frame counts, sizes, problems (extra: paths)
    driver = requests_since(proxy, mark, bucket)
    whole = {key for kind, key, _ in driver if kind == "GET"}
    assert all(key.endswith(tuple(whole_ok)) for key in whole), whole  # never a video or a tar whole
    sizes = {k: s.size for k, s in ObjectPath(url).rglob_files().items()}
    costs = {}
    for info_l, info_r in zip(infos_local, infos_remote):
        if info_l.problem:
            continue
        own_bytes = sum(size for key, size in sizes.items() if owns(info_r, key))
        forget_blocks()  # the item as a fresh worker reads it: nothing kept from the driver's plan
        got, item = [], []
        for part in (remote.read_frames, remote.read_hands, remote.intrinsics):  # as decode_item calls them
            mark = len(proxy.log)
            got.append(read_sequence(remote, info_r, part))
            step = requests_since(proxy, mark, bucket)
            read = sum(size for kind, _, size in step if kind in GETS)
            assert read <= own_bytes, (info_r.sequence, part.__name__, read, own_bytes)  # its own objects, at most once
            item += step
        assert_same(
            tuple(read_sequence(local, info_l, p) for p in (local.read_frames, local.read_hands, local.intrinsics)),
            tuple(got),
        )
        keys = {key.removeprefix("release/") for _, key, _ in item if key.startswith("release/")}
        foreign = sorted(k for k in keys if not owns(info_r, k))
        assert not foreign, f"{info_r.sequence} read other sequences' objects: {foreign}"
        costs[info_r.sequence] = {"requests": len(item), "bytes": sum(size for kind, _, size in item if kind in GETS)}
        assert 0 < costs[info_r.sequence]["bytes"] <= own_bytes  # the whole item: each own object once at most
        assert not any((scratch / "items").glob("*")), "an item left its fetched files on scratch"
    assert costs
    return costs


def layout_message(cls, kwargs: dict, root_local: Path, url: str) -> tuple[list[str], list[str]]:
    return (
        [m.replace(str(root_local), "ROOT") for m in cls.layout_problems(dict(kwargs, root=str(root_local)))],
        [m.replace(url, "ROOT") for m in cls.layout_problems(dict(kwargs, root=url))],
    )


# --------------------------------------------------------------------------- the sources


def test_arctic_from_a_bucket(tmp_path, s3_bucket, faulty, scratch):
    from test_source_arctic import IOI, write_mano_with_left_bug, write_meta, write_sequence

    from vidihand.hands.mano import load_mano_pickle
    from vidihand.sources.arctic import ArcticSource

    mano = write_mano_with_left_bug(tmp_path / "mano")
    raw = {s: load_mano_pickle(mano / f"MANO_{s.upper()}.pkl") for s in ("left", "right")}
    data = tmp_path / "arctic"
    write_meta(data, {"s01": IOI, "s05": IOI})
    write_sequence(data, raw, "s01", "box_grab_01", 8, seed=1)  # trim_frames=0: every labelled frame
    write_sequence(data, raw, "s05", "box_use_01", 8, seed=2)

    def owns(info, key):
        sid, seq = info.sequence.split("/")
        return key.startswith((f"raw_seqs/{sid}/{seq}.", f"images/{sid}/{seq}/")) or key.startswith(
            ("meta/", "splits_json/")
        )

    check_bucket_source(
        lambda root: ArcticSource(root, str(mano), trim_frames=0),
        data,
        s3_bucket,
        faulty,
        scratch,
        owns,
        whole_ok=(".npy", ".json"),
    )
    # the driver reads one image per sequence (its size), never the frames
    url = f"s3://{s3_bucket}/release"
    mark = len(faulty.log)
    ArcticSource(url, str(mano), trim_frames=0).sequences()
    jpegs = [k for kind, k, _ in requests_since(faulty, mark, s3_bucket) if kind in GETS and k.endswith(".jpg")]
    assert len(jpegs) == 2
    # a missing part on the bucket: the disk's message, the URL whole
    (data / "meta" / "misc.json").unlink()
    ObjectPath(f"{url}/meta/misc.json").unlink()
    on_disk, on_bucket = layout_message(ArcticSource, {}, data, url)
    assert on_disk == on_bucket == ["ROOT: missing meta/misc.json (ARCTIC's unpacked release holds them)"]
    assert ArcticSource.layout_problems({"root": f"s3://{s3_bucket}/elsewhere"}) == [
        f"s3://{s3_bucket}/elsewhere: no such folder"
    ]


def test_hot3d_from_a_bucket(tmp_path, s3_bucket, faulty, scratch):
    from test_source_hot3d import T, make_scene, write_clip

    from vidihand.hands.synthetic import write_synthetic_mano
    from vidihand.sources.hot3d import Hot3dClipsSource

    mano = write_synthetic_mano(tmp_path / "mano")
    data = tmp_path / "hot3d"
    for i in (1, 2):
        write_clip(data / "train_aria" / f"clip-{i:06d}.tar", make_scene(i, T + 1, mano))

    def owns(info, key):
        return key == f"{info.sequence}.tar" or key == "clip_definitions.json"

    check_bucket_source(
        lambda root: Hot3dClipsSource(root, str(mano), test_fraction=0.5), data, s3_bucket, faulty, scratch, owns
    )
    url = f"s3://{s3_bucket}/release"
    on_disk, on_bucket = layout_message(Hot3dClipsSource, {"subsets": ["train_quest3"]}, data, url)
    assert on_disk == on_bucket and "train_quest3: no such subset folder" in on_bucket[0]


def test_hoi4d_from_a_bucket(tmp_path, s3_bucket, faulty, scratch):
    from test_source_hoi4d import GOOD, write_sequence

    from vidihand.hands.mano import load_hand_models, load_mano_pickle
    from vidihand.hands.synthetic import write_synthetic_mano
    from vidihand.sources.hoi4d import HOI4DSource

    mano = write_synthetic_mano(tmp_path / "mano", seed=4)
    raw = {s: load_mano_pickle(mano / f"MANO_{s.upper()}.pkl") for s in ("left", "right")}
    data = tmp_path / "hoi4d"
    models = load_hand_models(mano)
    for i, (name, labels) in enumerate(GOOD.items()):
        write_sequence(data, raw, name, 12, labels, seed=i, models=models)

    def owns(info, key):
        return info.extra["name"] in key or key.startswith(f"camera_params/{info.extra['camera']}/")

    check_bucket_source(lambda root: HOI4DSource(root, str(mano)), data, s3_bucket, faulty, scratch, owns, (".npy",))
    url = f"s3://{s3_bucket}/release"
    shutil.rmtree(data / "camera_params")
    for key in ObjectPath(f"{url}/camera_params").rglob_files():
        ObjectPath(f"{url}/camera_params/{key}").unlink()
    on_disk, on_bucket = layout_message(HOI4DSource, {}, data, url)
    assert on_disk == on_bucket == ["ROOT: no camera_params/ (the per-camera intrin.npy files)"]


def test_egodex_from_a_bucket(tmp_path, s3_bucket, faulty, scratch):
    from test_source_egodex import T, write_episode

    from vidihand.sources.egodex import EgoDexSource

    data = tmp_path / "egodex"
    K = np.array([[150.0, 0, 90], [0, 150.0, 50], [0, 0, 1]])
    write_episode(data / "part1" / "stack_cups", 0, T + 1, 1, K)
    write_episode(data / "part1" / "stack_cups", 1, T + 1, 2, None)

    def owns(info, key):
        return key.startswith(info.sequence + ".")  # part/task/N.hdf5 and part/task/N.mp4

    costs = check_bucket_source(lambda root: EgoDexSource(root), data, s3_bucket, faulty, scratch, owns)
    assert set(costs) == {"part1/stack_cups/0", "part1/stack_cups/1"}
    url = f"s3://{s3_bucket}/release"
    on_disk, on_bucket = layout_message(EgoDexSource, {"parts": ["part9"]}, data, url)
    assert on_disk == on_bucket and "no such EgoDex part folder" in on_bucket[0]


# --------------------------------------------------------------------------- weights


def test_backbone_folder_from_a_bucket(tmp_path, s3_bucket, faulty, scratch):
    """The tiny diffusers folder `save_pretrained` writes: its identity computed from the objects
    (the driver keeps no copy), loaded through one staged copy per node, reused while the ETags
    hold, a replaced object fetched again, alone, and refused where a run recorded the old bytes."""
    from diffusers import WanVACEPipeline
    from safetensors.torch import save_file

    from cache_schema.storage import StorageError
    from pipeline.identity import backbone_identity, vae_identity, with_recorded_weights
    from vidihand.backbone import Backbone, build_backbone, check_local_folder
    from vidihand.backbone.vae import load_vae

    folder = tmp_path / "wan_vace_tiny"
    tiny = Backbone.tiny(seed=0)
    pipe = WanVACEPipeline(
        tokenizer=None, text_encoder=None, vae=tiny.vae, scheduler=tiny_scheduler(), transformer=tiny.transformer
    )
    pipe.save_pretrained(folder)
    url = upload(folder, s3_bucket, "wan_vace_tiny")
    local_cfg = {"source": "folder", "path": str(folder), "precision": "fp32", "vace_checkpoint": None}
    remote_cfg = dict(local_cfg, path=url)

    recorded = backbone_identity(remote_cfg)
    assert recorded == backbone_identity(local_cfg)
    assert not (scratch / "trees").exists()  # the identity read the objects: no copy on the driver

    mark = len(faulty.log)
    loaded = build_backbone(remote_cfg)
    assert loaded.weights_hash() == tiny.weights_hash()
    first = requests_since(faulty, mark, s3_bucket)
    assert sum(size for kind, _, size in first if kind in GETS) >= sum(
        p.stat().st_size for p in folder.rglob("*") if p.is_file()
    )

    mark = len(faulty.log)
    staged = check_local_folder(url)  # a later run on this node: the copy is reused
    again = requests_since(faulty, mark, s3_bucket)
    assert not [key for kind, key, _ in again if kind in GETS and key.endswith(".safetensors")], again

    # replace the VAE's weights (another seed's): found by its ETag, fetched again alone
    vae_key = "vae/diffusion_pytorch_model.safetensors"
    other = tmp_path / "other.safetensors"
    save_file({k: v.contiguous() for k, v in Backbone.tiny(seed=1).vae.state_dict().items()}, str(other))
    ObjectPath(f"{url}/{vae_key}").upload(other)
    mark = len(faulty.log)
    assert check_local_folder(url) == staged
    fetched_again = {key for kind, key, _ in requests_since(faulty, mark, s3_bucket) if kind in GETS}
    assert {k for k in fetched_again if k.endswith(".safetensors")} == {f"wan_vace_tiny/{vae_key}"}
    assert (staged / vae_key).read_bytes() == other.read_bytes()
    assert (staged / "transformer").is_dir()
    assert backbone_identity(remote_cfg)["weights"][vae_key] != backbone_identity(local_cfg)["weights"][vae_key]

    # a worker of a run whose driver recorded the old bytes: refused by name, not run under the old identity
    workers_cfg = with_recorded_weights(remote_cfg, recorded)
    assert workers_cfg["weights_sha256"] == recorded["weights"]
    assert with_recorded_weights(local_cfg, recorded) == local_cfg  # a folder on a disk: nothing added
    with pytest.raises(StorageError, match=f"{vae_key}: its bytes hash to .* the run recorded"):
        build_backbone(workers_cfg)
    with pytest.raises(StorageError, match=f"{vae_key}: its bytes hash to .* the run recorded"):
        load_vae(workers_cfg)  # encode's VAE alone (vae_identity names the same file by its name)
    assert with_recorded_weights(remote_cfg, vae_identity(remote_cfg))["weights_sha256"] == {
        vae_key: backbone_identity(remote_cfg)["weights"][vae_key]
    }
    build_backbone(with_recorded_weights(remote_cfg, backbone_identity(remote_cfg)))  # a new run's identity: accepted


def tiny_scheduler():
    from vidihand.backbone import make_scheduler

    return make_scheduler(50, 5.0)


def test_mano_pair_from_a_bucket_restaged_when_replaced(tmp_path, s3_bucket, faulty, scratch):
    from cache_schema.storage import StorageError, tree_sha256
    from vidihand.hands.synthetic import write_synthetic_mano

    pair = write_synthetic_mano(tmp_path / "mano", seed=0)
    url = upload(pair, s3_bucket, "mano")
    copy = stage_tree(url)
    assert sorted(p.name for p in copy.iterdir()) == ["MANO_LEFT.pkl", "MANO_RIGHT.pkl"]
    assert all((copy / n).read_bytes() == (pair / n).read_bytes() for n in ("MANO_LEFT.pkl", "MANO_RIGHT.pkl"))
    recorded = tree_sha256(url)

    mark = len(faulty.log)
    assert stage_tree(url, expected_sha256=recorded) == copy
    assert not [k for kind, k, _ in requests_since(faulty, mark, s3_bucket) if kind in GETS]  # one listing, no GET

    other = write_synthetic_mano(tmp_path / "other", seed=5)
    ObjectPath(f"{url}/MANO_LEFT.pkl").upload(other / "MANO_LEFT.pkl")
    mark = len(faulty.log)
    with pytest.raises(StorageError, match="MANO_LEFT.pkl: its bytes hash to .* the run recorded"):
        stage_tree(url, expected_sha256=recorded)  # the run's identity names the old bytes
    assert {k for kind, k, _ in requests_since(faulty, mark, s3_bucket) if kind in GETS} == {"mano/MANO_LEFT.pkl"}
    assert (copy / "MANO_LEFT.pkl").read_bytes() == (other / "MANO_LEFT.pkl").read_bytes()
    assert (copy / "MANO_RIGHT.pkl").read_bytes() == (pair / "MANO_RIGHT.pkl").read_bytes()


def egodex_release(folder: Path) -> Path:
    from test_source_egodex import T, write_episode

    write_episode(folder / "part1" / "stack_cups", 0, 2 * T, 1, None)
    write_episode(folder / "part1" / "stack_cups", 1, 2 * T, 2, None)
    return folder


def decode_disk_and_bucket(tmp_path: Path, data: Path, url: str, scratch: Path) -> None:
    """decode's own plan and work function (no CLI, no Ray) on an EgoDex root on disk and on its
    upload `url`: the same segment shard and tables, byte for byte; the completion records differ
    only in the input identity (size + ETag of an object, size + mtime of a file) and the stamps."""
    import json

    from test_source_egodex import T

    import stages  # noqa: F401 — registers the stages
    from cache_schema import artifact as art
    from pipeline.config import load_config
    from pipeline.context import RunContext
    from pipeline.stage import REGISTRY
    from stages.decode import decode_item

    trees = {}
    for name, root in (("disk", str(data)), ("bucket", url)):
        overrides = ["dataset=egodex", f"paths.datasets.egodex={root}", f"paths.root={tmp_path / name}"]
        ctx = RunContext(load_config([*overrides, f"dataset.segment.num_frames={T}", "dataset.preprocess.height=54"]))
        stage = REGISTRY["decode"]
        plan = stage.planned(ctx)
        assert stage.input_problems(ctx, frozenset()) == []  # the layout check, on either
        art.open_or_create(plan.root, plan.schema.name, plan.schema.version, plan.provenance_inputs, plan.meta)
        stage.prepare(ctx, plan)
        for payload in stage.payloads(ctx, plan, plan.items):
            assert decode_item(payload)["segments"]
        trees[name] = plan.root
    files = {n: sorted(str(p.relative_to(t)) for p in t.rglob("*") if p.is_file()) for n, t in trees.items()}
    assert files["disk"] == files["bucket"] and any(f.startswith("frames.zarr/") for f in files["disk"])
    for rel in files["disk"]:
        disk, bucket = (trees["disk"] / rel).read_bytes(), (trees["bucket"] / rel).read_bytes()
        if not rel.startswith("done/"):
            assert disk == bucket, rel
            continue
        a, b = json.loads(disk)["items"], json.loads(bucket)["items"]
        for x, y in zip(a, b):
            assert x["checksum"] == y["checksum"] and x["info"]["segments"] == y["info"]["segments"]
            assert [f[:2] for f in x["files"]] == [f[:2] for f in y["files"]]
            assert x["info"]["input_identity"] != y["info"]["input_identity"]
    assert not any((scratch / "items").glob("*"))


def test_decode_items_from_a_bucket_write_the_bytes_of_a_disk(tmp_path, s3_bucket, scratch):
    data = egodex_release(tmp_path / "egodex")
    decode_disk_and_bucket(tmp_path, data, upload(data, s3_bucket, "egodex"), scratch)


def test_decode_items_from_gcs_write_the_bytes_of_a_disk(tmp_path, gcs_server, gcs_bucket, scratch):
    """The same on gs:// (fake-gcs-server, tests/emulators.py): the release seeded through the
    emulator's JSON upload (it has no XML PUT, obstore's only write: GCS_LACKS), read back through
    the storage layer's GCS client, the output root on disk."""
    from cache_schema.storage import configure

    data = egodex_release(tmp_path / "egodex")
    for path in sorted(p for p in data.rglob("*") if p.is_file()):
        gcs_server.upload(gcs_bucket, f"egodex/{path.relative_to(data)}", path.read_bytes())
    configure({"allow_http": True})  # the emulator listens on plain http (storage.client.allow_http)
    try:
        decode_disk_and_bucket(tmp_path, data, f"gs://{gcs_bucket}/egodex", scratch)
    finally:
        configure(None)
