"""cache_schema/bundle.py: the model bundle's folder, written by export and read by infer."""

from __future__ import annotations

import json

import pytest

from cache_schema import bundle as bf
from cache_schema.storage import file_sha256


def _sources(tmp_path, vace: bool):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("decoder", "prompt", "vace"):
        (src / name).write_bytes(name.encode() * 3)
    return src / "decoder", src / "prompt", (src / "vace" if vace else None)


@pytest.mark.parametrize("vace", [False, True])
def test_a_written_bundle_reads_back_with_every_file_and_its_hash(tmp_path, vace):
    decoder, prompt, vace_file = _sources(tmp_path, vace)
    out = tmp_path / "model" / "L15_s7"
    out.mkdir(parents=True)
    body = {"tap": "L15_s7", "segment": {"num_frames": 17}}
    names = bf.write_bundle(out, body, decoder, prompt, vace_file)
    expected_names = sorted(["decoder.safetensors", "prompt_embedding.safetensors"] + (["vace.safetensors"] * vace))
    assert names == expected_names
    files = {name: file_sha256(out / name) for name in names}
    expected = {**body, "schema": "model_bundle", "version": 2, "files": files}
    assert (out / "bundle.json").read_text() == json.dumps(expected, indent=1, sort_keys=True)
    assert (out / "decoder.safetensors").read_bytes() == b"decoder" * 3
    assert bf.read_bundle(out) == expected
    assert bf.bundle_sha256(out) == file_sha256(out / "bundle.json")
    parts = bf.bundle_files(out, expected)
    assert (parts.decoder, parts.prompt) == (out / "decoder.safetensors", out / "prompt_embedding.safetensors")
    assert parts.vace == (out / "vace.safetensors" if vace else None)
    assert sorted(p.name for p in out.iterdir()) == sorted(names + ["bundle.json"])  # no temporary left


def test_a_changed_or_missing_file_is_refused_by_name(tmp_path):
    decoder, prompt, _ = _sources(tmp_path, False)
    out = tmp_path / "b"
    out.mkdir()
    bf.write_bundle(out, {}, decoder, prompt)
    (out / "decoder.safetensors").write_bytes(b"other")
    with pytest.raises(bf.BundleError, match="decoder.safetensors does not match its SHA-256 in bundle.json"):
        bf.read_bundle(out)
    (out / "decoder.safetensors").write_bytes(b"decoder" * 3)
    (out / "prompt_embedding.safetensors").unlink()
    with pytest.raises(bf.BundleError, match="prompt_embedding.safetensors is missing; copy the whole bundle folder"):
        bf.read_bundle(out)
    (out / "bundle.json").write_text("{")
    with pytest.raises(bf.BundleError, match="not valid JSON"):
        bf.read_bundle(out)
