"""Staging through node-local scratch, for a location that is not a local file.

A location on an object store is filled from scratch (`staged_output`, `upload_tree`) and read
through scratch (`stage_input`). On a local root both helpers hand back the location itself, so
nothing changes on a disk.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import MissingObject, StorageError
from .path import location
from .scratch import SCRATCH_ENV, STAGE_LIMIT_ENV, scratch_root, scratch_tag, stage_limit_bytes


class staged_output:
    """`with staged_output(loc) as folder:` write files into `folder`; on a clean exit they are on
    `loc`. A local `loc` is the folder itself. On an object store `folder` is fresh node-local
    scratch, and on exit every file is uploaded whole (`put_file`), the names in `last` after all
    the others (a reader that checks for them sees the rest complete), then the scratch goes.
    Objects under the `replace` prefixes of `loc` that this run did not write are deleted (a set of
    panels redrawn with other names). An exception uploads nothing."""

    def __init__(self, loc, last: tuple[str, ...] = (), replace: tuple[str, ...] = ()):
        self.loc, self.last, self.replace = location(loc), tuple(last), tuple(replace)
        self.folder: Path | None = None

    def __enter__(self) -> Path:
        if isinstance(self.loc, Path):
            return self.loc
        import tempfile

        self.folder = Path(tempfile.mkdtemp(prefix=f"out-{scratch_tag(self.loc)}-", dir=scratch_root()))
        return self.folder

    def __exit__(self, kind, exc, tb) -> None:
        if self.folder is None:
            return
        import shutil

        try:
            if kind is None:
                upload_tree(self.folder, self.loc, last=self.last, replace=self.replace)
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)


def upload_tree(folder: Path, loc, last: tuple[str, ...] = (), replace: tuple[str, ...] = ()) -> list[str]:
    """Upload every file under the local `folder` to `loc` (keys relative to it); `last` go last."""
    loc = location(loc)
    files = sorted(str(p.relative_to(folder)).replace(os.sep, "/") for p in Path(folder).rglob("*") if p.is_file())
    order = sorted(files, key=lambda rel: (rel in last, last.index(rel) if rel in last else 0, rel))
    for rel in order:
        (loc / rel).upload(Path(folder) / rel)
    for prefix in replace:
        for rel in (loc / prefix).rglob_files():
            key = f"{prefix.strip('/')}/{rel}"
            if key not in files:
                (loc / key).unlink(missing_ok=True)
    return files


def stage_input(loc, limit_bytes: int | None = None) -> Path:
    """A node-local copy of an input on an object store (a file, or every object under a folder),
    fetched once per node and kept while the objects keep their size and ETag; a local `loc` is
    returned as it is. `limit_bytes` bounds what one input may stage (a clear error beyond it,
    naming the input). Two processes staging one input each write their own temporary copy and
    rename it in: either's is whole."""
    import json as _json
    import shutil
    import tempfile

    loc = location(loc)
    if isinstance(loc, Path):
        return loc
    if limit_bytes is None:
        limit_bytes = stage_limit_bytes()
    storage = loc.storage
    single = storage.stat(loc.key)
    listing = {"": single} if single is not None else loc.rglob_files()
    if not listing:
        raise MissingObject(f"{loc}: not found (no object, and no objects under it)")
    total = sum(s.size for s in listing.values())
    if limit_bytes is not None and total > limit_bytes:
        raise StorageError(
            f"{loc}: {total / 1e9:.2f} GB is more than the {limit_bytes / 1e9:.2f} GB a staged input may take "
            f"on node-local scratch ({scratch_root()}); raise storage.stage_limit_gb ({STAGE_LIMIT_ENV}) on a "
            f"larger disk (storage.scratch_dir, {SCRATCH_ENV}), or put the input on a disk every node mounts"
        )
    name = loc.name or loc.bucket
    target = scratch_root() / "inputs" / scratch_tag(loc) / name
    stamp_file = target.parent / ".stamps.json"
    wanted = {k: [s.size, s.version] for k, s in sorted(listing.items())}
    try:
        if _json.loads(stamp_file.read_text()) == wanted and target.exists():
            return target
    except (OSError, ValueError):
        pass
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".staging-", dir=target.parent))
    try:
        data = tmp / name
        for rel, st in listing.items():
            dest = data / rel if rel else data
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(storage.read(f"{loc.key}/{rel}".strip("/") if rel else loc.key))
            if st.mtime_ns:  # the object's time: what an input's identity (size, mtime) then sees
                os.utime(dest, ns=(st.mtime_ns, st.mtime_ns))
        if target.exists():
            shutil.rmtree(target) if target.is_dir() else target.unlink()
        os.replace(data, target)
        (tmp / "stamps").write_text(_json.dumps(wanted))
        os.replace(tmp / "stamps", stamp_file)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target
