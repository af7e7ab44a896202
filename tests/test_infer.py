"""The trained-model bundle (`export`) and inference on the user's videos (`infer`), through the CLI
on a small synthetic run (tiny backbone, tiny decoder trained for a few steps)."""

from __future__ import annotations

import json

import pytest
from helpers import run_cli

from cache_schema import artifact as art

SMALL = [
    "dataset.kwargs.num_sequences=4",
    "dataset.kwargs.frames_per_sequence=9",
    "dataset.kwargs.width=80",
    "dataset.kwargs.height=64",
    "dataset.kwargs.test_fraction=0.25",
    "dataset.segment.num_frames=9",
    "dataset.preprocess.height=64",
    "extract.sampler.num_steps=3",
    "extract.taps=[L15_s2]",
    "decoder.tap=L15_s2",
    "decoder.train.batch_size=2",
    "decoder.train.steps=2",
    "decoder.train.checkpoint_every=2",
    "decoder.train.log_every=1",
    "ray.num_cpus=2",
    "finetune.enabled=false",
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer") / "run"
    for stage in ("decode", "extract", "train_decoder", "export"):
        result = run_cli("run", f"stage={stage}", f"paths.root={root}", *SMALL)
        assert result.returncode == 0, stage + result.stdout + result.stderr[-3000:]
    return root


def test_export_writes_a_self_describing_bundle(trained):
    model = trained / "model"
    bundle = json.loads((model / "bundle.json").read_text())
    assert set(bundle["files"]) == {"decoder.safetensors", "prompt_embedding.safetensors"}  # no fine-tune ran
    for name, sha in bundle["files"].items():
        assert art.file_sha256(model / name) == sha
    ckpt = sorted((trained / "decoders" / "L15_s2" / "checkpoints").glob("step_*"))[-1] / "model.safetensors"
    assert art.file_sha256(ckpt) == bundle["files"]["decoder.safetensors"]
    features = art.read_meta(trained / "features").provenance_inputs
    assert bundle["backbone"] == features["backbone"] and bundle["backbone"]["vace_checkpoint_sha256"] is None
    assert bundle["sampler"]["num_steps"] == 3 and bundle["sampler"]["schedule"] == features["sampler"]["schedule"]
    assert bundle["tap"] == "L15_s2" and bundle["segment"] == {"num_frames": 9}
    assert bundle["preprocess"] == {"height": 64, "pad_multiple": 16}
    assert bundle["decoder"]["preset"] == "tiny" and bundle["decoder"]["in_channels"] == 32
    assert bundle["conventions"]["sides"] == ["left", "right"] and bundle["training"]["steps"] == 2
    assert (
        bundle["hand_model_sha256"]
        == art.read_meta(trained / "decoders" / "L15_s2").provenance_inputs["hand_model_sha256"]
    )
    status = run_cli("status", f"paths.root={trained}", *SMALL).stdout
    assert "export         complete" in status
    again = run_cli("run", "stage=export", f"paths.root={trained}", *SMALL)
    assert again.returncode == 0 and (model / "bundle.json").read_text() == json.dumps(bundle, indent=1, sort_keys=True)
