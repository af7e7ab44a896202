"""Frame codecs through zarr's codec pipeline (round trip, checksums, provenance), and latent cache
storage dtypes (float16 / bfloat16 read back by the fine-tune's loader, their effect on the loss)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest
import torch
import zarr
from helpers import reduced_demo

from cache_schema import codecs, integrity
from cache_schema import latents as lat
from cache_schema import segments as seg
from pipeline.config import load_config
from pipeline.context import RunContext

REPO = str(__import__("pathlib").Path(__file__).resolve().parents[1])


def textured_frames(t=5, h=64, w=96, seed=0) -> np.ndarray:
    """Smooth colour gradients plus mild noise: image-like content a JPEG encodes well."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    frames = []
    for i in range(t):
        base = np.stack([x * 255 / w, y * 255 / h, (x + y + 7 * i) % 255], axis=-1)
        frames.append(np.clip(base + rng.normal(0, 3, base.shape), 0, 255).astype(np.uint8))
    return np.stack(frames)


def psnr(a, b) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((a.astype(float) - b.astype(float)) ** 2)))


@pytest.mark.parametrize("spec", [{"name": "jpeg", "quality": 90}, {"name": "jpegxl", "quality": 90}])
def test_lossy_round_trip_is_a_zarr_read_and_checksums_what_reads_back(tmp_path, spec):
    frames = textured_frames()
    grid = seg.grid_name(*frames.shape[:3])
    lossy, exact = seg.SegmentStore(tmp_path / "lossy"), seg.SegmentStore(tmp_path / "exact")
    lossy.create_arrays({grid: 2}, spec)
    exact.create_arrays({grid: 2}, None)
    checksum = lossy.write_segment(grid, 1, frames)
    exact_sum = exact.write_segment(grid, 1, frames)
    back = lossy.read_segment(grid, 1)
    assert back.shape == frames.shape and back.dtype == np.uint8
    assert not np.array_equal(back, frames) and psnr(back, frames) > 30  # lossy, but close
    assert checksum == seg.frames_checksum(back) != exact_sum  # the record promises the decoded bytes
    assert np.array_equal(exact.read_segment(grid, 1), frames)  # lossless stays bit exact
    assert np.array_equal(back, codecs.roundtrip(frames, codecs.normalize(spec)))
    with pytest.raises(integrity.MissingShard):  # an unwritten row is an error, never the fill value
        lossy.read_segment(grid, 0)

    def size(store):
        return sum(p.stat().st_size for p in (store.root / seg.FRAMES / grid / "c").rglob("*") if p.is_file())

    assert size(lossy) * 3 < size(exact)
    # The codec and its settings are in the array's own metadata; a fresh process reads it with zarr.
    meta = json.loads((tmp_path / "lossy" / seg.FRAMES / grid / "zarr.json").read_text())
    inner = meta["codecs"][0]["configuration"]["codecs"]
    assert inner == [
        {
            "name": codecs.CODEC_ID,
            "configuration": codecs.ImageCodec(
                **{k: v for k, v in codecs.normalize(spec).items() if k != "name"}, format=spec["name"]
            ).to_dict()["configuration"],
        }
    ]
    assert seg.array_codec(zarr.open_array(tmp_path / "lossy" / seg.FRAMES / grid)) == codecs.normalize(spec)
    code = (
        "import sys, numpy as np; from cache_schema.segments import SegmentStore, frames_checksum; "
        f"print(frames_checksum(SegmentStore(sys.argv[1]).read_segment('{grid}', 1)))"
    )
    other = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "lossy")],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={"PYTHONPATH": REPO, "PATH": "/usr/bin:/bin"},
    )
    assert other.returncode == 0, other.stderr
    assert other.stdout.strip() == checksum  # decoding is deterministic across processes


def test_codec_settings_are_checked_and_a_store_with_another_codec_is_refused(tmp_path):
    assert codecs.normalize(None) == codecs.normalize({"name": "lossless", "quality": 50}) == {"name": "lossless"}
    assert codecs.normalize("jpeg") == {"name": "jpeg", "quality": 90, "subsampling": "444"}
    for bad, text in [
        ({"name": "png"}, "not a known frame codec"),
        ({"name": "jpeg", "quality": 0}, "quality=0 must be in 1..100"),
        ({"name": "jpeg", "subsampling": "422"}, "subsampling='422'"),
        ({"name": "jpeg", "level": 3}, "unknown key(s) ['level']"),
    ]:
        with pytest.raises(codecs.CodecError, match=__import__("re").escape(text)):
            codecs.normalize(bad, "decode.codec")
    assert codecs.resolve(None, {"storage": {"frames": "jpeg"}}, "frames", "x")["name"] == "jpeg"
    assert codecs.resolve({"name": "lossless"}, {"storage": {"frames": "jpeg"}}, "frames", "x")["name"] == "lossless"
    store = seg.SegmentStore(tmp_path)
    store.create_arrays({"5x64x96": 1}, {"name": "jpeg", "quality": 80})
    store.create_arrays({"5x64x96": 1}, {"name": "jpeg", "quality": 80})  # idempotent
    with pytest.raises(Exception, match="is stored with codec .*quality': 80.*force=true"):
        store.create_arrays({"5x64x96": 1}, {"name": "jpeg", "quality": 90})


SMALL = reduced_demo(
    "dataset.kwargs.num_sequences=2", "dataset.kwargs.frames_per_sequence=5", "dataset.segment.num_frames=5"
)


def test_the_codec_is_part_of_the_provenance_of_frames_and_targets(tmp_path):
    from stages.decode import DecodeStage
    from stages.render import RenderStage

    def plans(*extra):
        ctx = RunContext(load_config([f"paths.root={tmp_path}", *SMALL, *extra]))
        return DecodeStage().plan(ctx), RenderStage().plan(ctx)

    (d0, r0), (d1, r1) = plans(), plans("decode.codec={name:jpeg,quality:85}", "render.codec=jpegxl")
    assert "codec" not in d0.provenance_inputs and d0.meta["codec"] == {"name": "lossless"}
    assert d1.provenance_inputs["codec"] == d1.meta["codec"] == {"name": "jpeg", "quality": 85, "subsampling": "444"}
    assert r1.provenance_inputs["codec"] == {"name": "jpegxl", "quality": 90, "effort": 3}
    from cache_schema.artifact import stable_hash

    assert stable_hash(d0.provenance_inputs) != stable_hash(d1.provenance_inputs)
    assert stable_hash(r0.provenance_inputs) != stable_hash(r1.provenance_inputs)
    # A dataset's storage default applies when the stage names none, and a stage setting wins.
    (d2, _), (d3, _) = (
        plans("dataset.storage.frames=jpeg"),
        plans("dataset.storage.frames=jpeg", "decode.codec=lossless"),
    )
    assert d2.meta["codec"]["name"] == "jpeg" and d3.meta["codec"]["name"] == "lossless"
    from pipeline.stage import PipelineError

    with pytest.raises(PipelineError, match="decode.codec.name='webm'"):
        plans("decode.codec=webm")


def test_latent_dtypes_round_trip_and_the_finetune_loader_reads_each(tmp_path):
    from vidihand.finetune.data import LatentBatches
    from vidihand.finetune.settings import PhaseSettings

    rng = np.random.default_rng(0)
    values = {n: (rng.standard_normal((16, 2, 4, 6)) * 2).astype(np.float32) for n in ("control", "skeleton")}
    inactive = rng.standard_normal((16, 2, 4, 6)).astype(np.float32)
    for dtype, torch_dtype in [("float32", torch.float32), ("float16", torch.float16), ("bfloat16", torch.bfloat16)]:
        cache = lat.LatentCache(tmp_path / dtype)
        cache.create_arrays({"2x4x6": 2}, ["skeleton"], dtype)
        sums = {n: cache.write("2x4x6", n, 1, v) for n, v in values.items()}
        cache.write("2x4x6", lat.INACTIVE, 0, inactive)
        cache.write_index(
            pa.Table.from_pylist(
                [
                    {
                        "segment_id": "s/a/000000",
                        "grid": "2x4x6",
                        "row": 1,
                        "dataset": "s",
                        "split": "train",
                        "kinds": ["skeleton"],
                    }
                ],
                schema=lat.INDEX_SCHEMA,
            )
        )
        expected = {n: torch.from_numpy(v).to(torch_dtype).float().numpy() for n, v in values.items()}
        for n in values:
            got = cache.read("2x4x6", n, 1)
            np.testing.assert_array_equal(got.astype(np.float32), expected[n])
            assert lat.array_checksum(got) == sums[n]  # verify recomputes what write promised
        assert cache.attrs()["dtype"] == dtype
        assert (
            str(zarr.open_array(tmp_path / dtype / lat.LATENTS / "2x4x6" / "control").dtype)
            == (lat.STORAGE_DTYPES[dtype])
        )
        x0, context = LatentBatches(tmp_path / dtype, PhaseSettings(kind="skeleton", split="train")).read([0])
        assert x0.dtype == context.dtype == torch.float32
        np.testing.assert_array_equal(x0[0].numpy(), expected["skeleton"])
        np.testing.assert_array_equal(context[0, 16:32].numpy(), expected["control"])
        if dtype != "float32":
            assert not np.array_equal(x0[0].numpy(), values["skeleton"])  # it really is stored narrower


def test_flow_matching_loss_of_narrow_latents_stays_close_to_float32():
    """The fine-tune's loss on VAE latents of a textured clip stored as float16 / bfloat16, against
    float32, at fixed sigmas and noise (the number the encode dtype choice rests on)."""
    from vidihand.backbone import TINY_BACKBONE, build_backbone, prompt_embeddings
    from vidihand.backbone.vae import LatentEncoder
    from vidihand.finetune.objective import flow_matching_loss

    torch.set_num_threads(1)
    backbone = build_backbone(TINY_BACKBONE)
    encoder = LatentEncoder(backbone.vae)
    frames = textured_frames(t=5, h=64, w=96)
    x0 = torch.from_numpy(encoder.latents(frames))[None]
    context = backbone.vace_context(frames)
    text = prompt_embeddings(TINY_BACKBONE, backbone)
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0))
    sigmas = [0.1, 0.3, 0.5, 0.7, 0.9]

    def loss(dtype):
        x, c = x0.to(dtype).float(), context.to(dtype).float()
        with torch.no_grad():
            return np.array(
                [float(flow_matching_loss(backbone.transformer, x, c, text, torch.tensor([s]), noise)) for s in sigmas]
            )

    reference = loss(torch.float32)
    rel = {
        name: np.abs(loss(d) - reference) / reference
        for name, d in [("float16", torch.float16), ("bfloat16", torch.bfloat16)]
    }
    print({k: float(v.max()) for k, v in rel.items()})
    assert 0 < rel["float16"].max() < 1e-3
    assert 0 < rel["bfloat16"].max() < 1e-2
    assert rel["float16"].max() < rel["bfloat16"].max()  # 10 vs 7 mantissa bits
