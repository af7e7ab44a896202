"""The trained-model bundle (`model_bundle` v2): written by `export`, read by `infer`.

```
model/{tap}/                     one bundle per trained tap (decoder.tap), as decoders/{tap}/
  bundle.json                    what to rebuild and how, and the SHA-256 of every file below
  decoder.safetensors            the decoder's weights (train_decoder's latest checkpoint)
  vace.safetensors               the fine-tuned VACE branch, when the features were extracted with one
  prompt_embedding.safetensors   the fixed prompt embedding the features were extracted with
  artifact.json                  the export's own provenance (cache_schema/artifact.py)
```

This module owns the folder's format: its file names (cache_schema/layout.py), `schema`,
`version` and `files` in bundle.json, how the files are put in place, and the checks a reader
makes (schema and version, every listed file present with its recorded SHA-256). What the rest
of bundle.json says (backbone identity, tap, sampler, preprocessing, decoder config, …) is
`export`'s to assemble from its upstream artifacts, and `infer`'s to use.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from .artifact import atomic_write_text
from .errors import ArtifactError
from .layout import BUNDLE_DECODER, BUNDLE_FILE, BUNDLE_PROMPT, BUNDLE_VACE, BUNDLE_VERSIONS_READ, MODEL
from .storage import file_sha256, locate, location, stage_input


class BundleError(ArtifactError):
    """A folder that is not a whole bundle this code reads; the message says what to do."""


@dataclass(frozen=True)
class BundleFiles:
    """Where a bundle's parts lie (under its folder, or a node-local copy of it)."""

    decoder: Path
    prompt: Path
    vace: Path | None  # None: the features were extracted without a fine-tuned VACE branch


def bundle_files(folder, bundle: dict) -> BundleFiles:
    """The files of a bundle read by `read_bundle`, under `folder`."""
    folder = location(folder)
    vace = folder / BUNDLE_VACE if BUNDLE_VACE in (bundle.get("files") or {}) else None
    return BundleFiles(folder / BUNDLE_DECODER, folder / BUNDLE_PROMPT, vace)


def bundle_sha256(folder) -> str:
    """The bundle's identity: the SHA-256 of its bundle.json, which lists every other file's."""
    return file_sha256(location(folder) / BUNDLE_FILE)


def write_bundle(folder, body: dict, decoder, prompt, vace=None) -> list[str]:
    """Put a bundle's files into `folder`, then its bundle.json (last: a reader finding it finds
    every file it lists). Returns the names of the files written beside bundle.json.

    Args:
        folder: the bundle folder, on disk or on an object store.
        body: the rest of bundle.json (plain values); `schema`, `version` and `files` are added here.
        decoder: the decoder's weights (a safetensors file).
        prompt: the prompt embedding the features were extracted with.
        vace: the fine-tuned VACE branch, or None.
    """
    folder = location(folder)
    files = {BUNDLE_DECODER: decoder, BUNDLE_PROMPT: prompt}
    if vace is not None:
        files[BUNDLE_VACE] = vace
    for name, source in files.items():
        _copy_whole(source, folder / name)
    bundle = {
        **body,
        "schema": MODEL.name,
        "version": MODEL.version,
        "files": {name: file_sha256(folder / name) for name in sorted(files)},
    }
    atomic_write_text(folder / BUNDLE_FILE, json.dumps(bundle, indent=1, sort_keys=True))
    return sorted(files)


def read_bundle(folder) -> dict:
    """bundle.json of a model bundle, every listed file present with its recorded SHA-256.

    Raises:
        BundleError: no bundle.json (naming a v1 bundle one folder up), not JSON, another schema
            or version, or a listed file missing or changed.
    """
    folder = location(folder)
    path = folder / BUNDLE_FILE
    if not path.exists():
        older = folder.parent / BUNDLE_FILE  # a v1 export wrote model/ itself, not model/{tap}/
        hint = f" ({older} is a bundle exported before bundles went per tap: infer.model={older.parent})"
        raise BundleError(
            f"infer.model={folder}: no {BUNDLE_FILE}; point infer.model at a folder written by "
            "python -m pipeline run stage=export" + (hint if older.exists() else "")
        )
    try:
        bundle = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: not valid JSON ({exc}); export the bundle again") from None
    if bundle.get("schema") != MODEL.name or bundle.get("version") not in BUNDLE_VERSIONS_READ:
        raise BundleError(
            f"{path}: a {bundle.get('schema')} v{bundle.get('version')} file, this code reads "
            f"{MODEL.name} v{'/v'.join(map(str, BUNDLE_VERSIONS_READ))}; export the bundle again"
        )
    for name, sha in sorted((bundle.get("files") or {}).items()):
        file = folder / name
        if not file.exists():
            raise BundleError(f"model bundle {folder}: {name} is missing; copy the whole bundle folder")
        if file_sha256(file) != sha:
            raise BundleError(f"model bundle {folder}: {name} does not match its SHA-256 in {BUNDLE_FILE}")
    return bundle


def _copy_whole(source, target) -> None:
    """One bundle file, visible whole or not at all (`Storage.copy_in`: on disk a temporary copy
    renamed in, on an object store one put); a source on an object store is read from its
    node-local copy (`stage_input`)."""
    storage, key = locate(target)
    storage.copy_in(key, stage_input(source))
