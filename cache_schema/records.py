"""Completion records, batched per work payload, and the compact completion index.

```
<artifact>/done/
  <item>.json                       a record of one item (the old one-item layout, still read)
  <first item>+<n-1>~<hash>.json    one record for every item of a payload of n items
  .index.parquet                    the completion index: one row per completed item
```

A record file holds, for each of its items, the checksum of what it wrote, the stage's info
and — where the stage gives them — the size and mtime of the data files it wrote ("stamps"),
plus a SHA-256 of the record itself: a torn or edited record vouches for nothing. A worker that
owns k items writes one record for all of them, after all their data (a run of N items makes
about N / k record files), so a kill loses at most the items in flight.

The index is a cache of the record files, never a source of truth: it lists each record file
with its size and mtime, and is reconciled with a listing of `done/` on every load (new files
are parsed, vanished or changed ones dropped), so status and resume parse only the records
written since the index was last saved. Lookups are vectorised over Arrow arrays (no per-item
Python objects are kept); the table is sorted by item so one item is found by bisection.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import logging
import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .errors import stable_hash
from .storage import MissingObject, Storage, locate, location, relative_key, storage_for, version_token

log = logging.getLogger(__name__)

DONE_DIR = "done"
INDEX_FILE = ".index.parquet"  # hidden: never taken for a record file
RECORD_VERSION = 2
SELF_KEY = "record_sha256"
MAX_STEM = 120  # bytes of the first item's name kept in a batch record's file name (255 is the limit)

INDEX_SCHEMA = pa.schema(
    [
        ("item", pa.string()),
        ("checksum", pa.string()),
        ("info", pa.string()),  # the stage's info, JSON
        ("files", pa.list_(pa.string())),  # stamped data files, relative to the artifact root
        ("sizes", pa.list_(pa.int64())),
        ("mtimes", pa.list_(pa.int64())),  # st_mtime_ns
        ("record", pa.string()),  # the record file (name under done/) that vouches for the item
        ("record_size", pa.int64()),
        ("record_mtime", pa.int64()),
        ("record_version", pa.string()),  # the ETag on an object store (on disk: record_mtime, not saved)
    ]
)


def item_filename(item_id: str) -> str:
    """A work item id (may contain '/') as one flat, reversible file name."""
    return item_id.replace("%", "%25").replace("/", "%2F") + ".json"


def record_name(item_ids: Sequence[str]) -> str:
    """The record file of a payload: the item's own name for one item (the old layout's name),
    else the first item's name, the count and a hash of the whole set (a payload redone with
    other items gets another name, so no two record files are ever written under one name by
    payloads of different items)."""
    ids = sorted(item_ids)
    if len(ids) == 1:
        return item_filename(ids[0])
    stem = item_filename(ids[0])[: -len(".json")].encode()[:MAX_STEM].decode(errors="ignore")
    return f"{stem}+{len(ids) - 1}~{hashlib.sha256(chr(10).join(ids).encode()).hexdigest()[:16]}.json"


def stamp(root, path) -> list:
    """[path relative to the artifact root, size, version] of a data file just written: the version
    is `st_mtime_ns` on disk, a hash of the ETag on an object store (`Storage.stamp`; one HEAD
    request)."""
    storage, key = locate(path)
    return [relative_key(path, root), *storage.stamp(key)]


# --------------------------------------------------------------------------- record files


def entry(item_id: str, checksum: str, info: dict | None = None, files: Iterable[list] | None = None) -> dict:
    """One item's part of a record: its checksum, info and optional data-file stamps."""
    out = {"item": item_id, "checksum": checksum, "info": info or {}}
    if files:
        out["files"] = [list(f) for f in files]
    return out


def record_body(entries: Sequence[dict]) -> tuple[str, str]:
    """(file name, JSON text) of the one record file vouching for `entries`."""
    if not entries:
        raise ValueError("a completion record needs at least one item")
    ids = [e["item"] for e in entries]
    if len(set(ids)) != len(ids):
        raise ValueError(f"a completion record lists an item twice: {sorted(ids)[:5]}")
    body = {"version": RECORD_VERSION, "items": sorted(entries, key=lambda e: e["item"]), "written_at": time.time()}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    # The record's own checksum covers its exact bytes (no re-serialisation to check it): the
    # SHA-256 of the JSON text, appended as its last key.
    digest = hashlib.sha256(text.encode()).hexdigest()
    return record_name(ids), f'{text[:-1]},"{SELF_KEY}":"{digest}"}}'


def write_record(root: str | Path, entries: Sequence[dict]) -> Path | str:
    """Write one record file for `entries` (call only after all of their data is written whole:
    fsynced on disk, a completed PUT on an object store). Its name is fixed by its set of items,
    so a retried payload replaces its own record whole, one write to the final key."""
    name, text = record_body(entries)
    store = storage_for(root)
    store.put(f"{DONE_DIR}/{name}", text.encode())
    return store.where(f"{DONE_DIR}/{name}")


def parse_record(path: str | Path, raw: str | None = None) -> list[dict] | None:
    """The entries a record file vouches for, or None when it is torn, edited or misnamed.

    `path` names the file (its base name is checked); `raw` is its text when already read
    (from an object store). Reads both layouts: the one-item record of schema v1 stores
    (`{"item", "checksum", "info", "written_at", "record_sha256"}`) and the batched record
    (`{"version": 2, "items": [...]}`).
    """
    try:
        if raw is None:
            with open(path) as fh:
                raw = fh.read()
        tail = len(SELF_KEY) + 71  # ,"record_sha256":"<64 hex>"}
        if raw.startswith('{"items":') and raw[-tail:].startswith(f',"{SELF_KEY}":"'):
            text = raw[:-tail] + "}"
            if hashlib.sha256(text.encode()).hexdigest() != raw[-66:-2]:
                return None
            entries = json.loads(text)["items"]  # past the checksum: written by `record_body`
            if os.path.basename(str(path)) != record_name([e["item"] for e in entries]):
                return None  # a record copied under another name vouches for nothing
            return entries
        body = json.loads(raw)  # the one-item record of v1 stores
        if not isinstance(body, dict) or "items" in body:
            return None
        claimed = body.pop(SELF_KEY, None)
        if claimed != stable_hash(body):
            return None
        if isinstance(body.get("item"), str) and os.path.basename(str(path)) == item_filename(body["item"]):
            return [{"item": body["item"], "checksum": body.get("checksum"), "info": body.get("info") or {}}]
    except (OSError, ValueError, TypeError, AttributeError, KeyError):
        return None
    return None


def list_record_files(root: str | Path) -> dict[str, tuple[int, int]]:
    """{record file name: (size, mtime_ns)} of `done/` (one listing; temporary files skipped)."""
    return {name: (size, mtime) for name, (size, mtime, _) in list_record_stamps(root).items()}


def list_record_stamps(root: str | Path | Storage) -> dict[str, tuple[int, int, str]]:
    """{record file name: (size, mtime_ns, version)}: one listing of `done/` (on disk a walk of the
    folder, version = mtime_ns; on an object store a request per 1000 records, version = the ETag)."""
    store = storage_for(root)
    out: dict[str, tuple[int, int, str]] = {}
    for key, st in store.list(DONE_DIR).items():
        name = key.rpartition("/")[2]
        if "/" not in key[len(DONE_DIR) + 1 :] and not name.startswith(".") and name.endswith(".json"):
            out[name] = (int(st.size), int(st.mtime_ns), st.version)
    return out


# --------------------------------------------------------------------------- the index


def _append_rows(cols: dict[str, list], name: str, size: int, mtime: int, version: str, entries: list[dict]) -> None:
    for e in entries:
        files = e.get("files") or ()
        cols["item"].append(e["item"])
        cols["checksum"].append(str(e.get("checksum")))
        cols["info"].append(json.dumps(e.get("info") or {}, separators=(",", ":")))
        cols["files"].append([f[0] for f in files])
        cols["sizes"].append([f[1] for f in files])
        cols["mtimes"].append([f[2] for f in files])
    n = len(entries)
    cols["record"] += [name] * n
    cols["record_size"] += [size] * n
    cols["record_mtime"] += [mtime] * n
    cols["record_version"] += [version] * n


class CompletionIndex:
    """The completed items of one artifact, as an Arrow table sorted by item."""

    def __init__(self, root: str | Path, table: pa.Table):
        self.root = location(root)
        self.table = table
        self._items = table.column("item").combine_chunks() if table.num_rows else pa.array([], pa.string())

    def __len__(self) -> int:
        return self.table.num_rows

    # ----------------------------------------------------------------- building

    @classmethod
    def load(cls, root: str | Path, save: bool = True) -> CompletionIndex:
        """The index, reconciled with the record files now in `done/` (and saved when it changed).

        Requests: one listing of `done/` (a request per 1000 records on an object store), one read
        of the index, one read per record file written since it was saved, one write when it changed.
        """
        store = storage_for(root)
        listing = list_record_stamps(store)
        key = f"{DONE_DIR}/{INDEX_FILE}"
        table = _read_index(store, key)
        had_index = table is not None
        changed = table is None
        kept: set[str] = set()
        if table is not None and table.num_rows:
            # one row per record file: its name, size and version as indexed, against the listing
            files = table.group_by("record").aggregate([("record_size", "max"), ("record_version", "max")])
            for name, size, version in zip(
                files.column("record").to_pylist(),
                files.column("record_size_max").to_pylist(),
                files.column("record_version_max").to_pylist(),
            ):
                now = listing.get(name)
                if now is not None and (now[0], now[2]) == (size, version):
                    kept.add(name)
            if len(kept) != files.num_rows:
                changed = True
                names = table.column("record").combine_chunks()
                table = table.filter(pc.is_in(names, value_set=pa.array(sorted(kept), pa.string())))
        new = sorted(set(listing) - kept)
        parts = [table] if table is not None and table.num_rows else []
        fresh_cols: dict[str, list] = {f.name: [] for f in INDEX_SCHEMA}
        for name in new:
            entries = _read_record(store, name)
            if entries is None:
                log.warning("ignoring damaged completion record %s", store.describe(f"{DONE_DIR}/{name}"))
                continue
            _append_rows(fresh_cols, name, *listing[name], entries)
        if new:
            changed = True
            parts.append(pa.Table.from_pydict(fresh_cols, schema=INDEX_SCHEMA))
        table = pa.concat_tables(parts) if parts else INDEX_SCHEMA.empty_table()
        if changed:
            table = _dedupe(table)
            if save and (listing or had_index):
                _save_index(store, key, table)
        return cls(root, table)

    # ----------------------------------------------------------------- lookups

    def positions(self, item_ids: Sequence[str] | pa.Array) -> np.ndarray:
        """Row of each item in the index, -1 where it has no record (one hash join)."""
        if not len(self) or not len(item_ids):
            return np.full(len(item_ids), -1, dtype=np.int64)
        ids = item_ids if isinstance(item_ids, pa.Array) else pa.array(list(item_ids), pa.string())
        pos = pc.index_in(ids, value_set=self._items)
        return np.asarray(pos.fill_null(-1), dtype=np.int64)

    def find(self, item_id: str) -> int:
        """Row of one item, -1 when absent (bisection on the sorted item column)."""
        i = bisect.bisect_left(_ArrowSeq(self._items), item_id)
        return i if i < len(self) and self._items[i].as_py() == item_id else -1

    def record(self, row: int) -> dict:
        """One row as the record dict stages take: {item, checksum, info, files}."""
        r = {name: self.table.column(name)[row].as_py() for name in ("item", "checksum", "info", "files")}
        sizes = self.table.column("sizes")[row].as_py() or []
        mtimes = self.table.column("mtimes")[row].as_py() or []
        r["info"] = json.loads(r["info"])
        r["files"] = [[f, s, m] for f, s, m in zip(r["files"] or [], sizes, mtimes)]
        r["record_file"] = self.table.column("record")[row].as_py()
        return r

    def stamps_hold(self, rows: np.ndarray) -> np.ndarray:
        """For each row: True when it stamps its data files and each still has its recorded size and
        mtime (one stat per file), False when one differs or is gone, and for unstamped rows."""
        out = np.zeros(len(rows), dtype=bool)
        if not len(rows):
            return out
        sub = self.table.take(pa.array(rows, pa.int64()))
        files = sub.column("files").combine_chunks()
        counts = np.asarray(pc.list_value_length(files).fill_null(0))
        flat_files = pc.list_flatten(files).to_pylist()
        sizes = np.asarray(pc.list_flatten(sub.column("sizes").combine_chunks()), dtype=np.int64)
        mtimes = np.asarray(pc.list_flatten(sub.column("mtimes").combine_chunks()), dtype=np.int64)
        ok = np.zeros(len(flat_files), dtype=bool)
        # one stat per file on disk, one listing of the artifact on an object store (`Storage.stamps`)
        now = storage_for(self.root).stamps(flat_files)
        for i, rel in enumerate(flat_files):
            found = now[rel]
            ok[i] = found is not None and found.size == sizes[i] and version_token(found) == mtimes[i]
        # per row: every one of its files held (rows without stamps stay False)
        ends = np.cumsum(counts)
        bad = np.concatenate([[0], np.cumsum(~ok)])
        failures = bad[ends] - bad[ends - counts]
        out[:] = (counts > 0) & (failures == 0)
        return out

    def record_files_of(self, rows: Iterable[int]) -> list[str]:
        rows = list(rows)
        if not rows:
            return []
        return sorted(set(self.table.column("record").take(pa.array(rows, pa.int64())).to_pylist()))


class _ArrowSeq:
    """A read-only sequence view of an Arrow string array, for `bisect`."""

    def __init__(self, array: pa.Array):
        self.array = array

    def __len__(self) -> int:
        return len(self.array)

    def __getitem__(self, i: int) -> str:
        return self.array[i].as_py()


def _dedupe(table: pa.Table) -> pa.Table:
    """Sort by item; where two record files claim one item (a payload retried after it wrote its
    record), the newer record wins."""
    if not table.num_rows:
        return table
    table = table.sort_by([("item", "ascending"), ("record_mtime", "descending"), ("record", "ascending")])
    items = table.column("item").combine_chunks()
    if len(pc.unique(items)) == len(items):
        return table
    keep = np.ones(len(items), dtype=bool)
    arr = items.to_numpy(zero_copy_only=False)
    keep[1:] = arr[1:] != arr[:-1]
    return table.filter(pa.array(keep))


# --------------------------------------------------------------------------- removal


def remove_items(root: str | Path, item_ids: Iterable[str], index: CompletionIndex | None = None) -> None:
    """Drop the records of `item_ids`: a record file that vouches for other items too is rewritten
    without them (under its new name), one that vouches only for them is deleted. Driver only,
    under the writer lock."""
    store = storage_for(root)
    wanted = set(item_ids)
    if not wanted:
        return
    index = index or CompletionIndex.load(root, save=False)
    rows = index.positions(sorted(wanted))
    files = index.record_files_of(int(r) for r in rows if r >= 0)
    for name in files:
        entries = _read_record(store, name) or []
        rest = [e for e in entries if e["item"] not in wanted]
        if rest:
            write_record(root, rest)
        store.delete(f"{DONE_DIR}/{name}")
    # also a one-item record of the old layout that the index did not know (e.g. torn index)
    for item in wanted:
        store.delete(f"{DONE_DIR}/{item_filename(item)}")
    store.flush(DONE_DIR)  # the deletions, durable


def restamp_items(root: str | Path, settled: Iterable[dict]) -> None:
    """Rewrite the records of items whose data files were proven unchanged by their checksums
    after the files' stamps moved (`index.record` dicts; a copy of the tree: `cp -r`, `aws s3
    sync`, a restore), with the stamps the files have now, so `status` trusts them unread again.

    A record vouches for a set of items and is named by it, so rewriting one with the same set
    replaces it whole, under the same key. Its other items keep their entries as they were
    (verified or not: the caller drops the ones that failed). Driver only, under the writer lock.
    """
    store = storage_for(root)
    items_of: dict[str, set[str]] = {}
    for r in settled:
        items_of.setdefault(r["record_file"], set()).add(r["item"])
    base = location(root)
    for name, items in sorted(items_of.items()):
        entries = _read_record(store, name)
        if not entries:
            continue  # torn since the index read it: its items are redone, not re-stamped
        for e in entries:
            if e["item"] in items and e.get("files"):
                e["files"] = [stamp(root, base / f[0]) for f in e["files"]]
        write_record(root, entries)


def damaged_record_files(root: str | Path) -> list[str]:
    """Record files in `done/` that vouch for nothing (torn, edited, misnamed): each is parsed."""
    store = storage_for(root)
    return [name for name in sorted(list_record_stamps(store)) if _read_record(store, name) is None]


def _read_record(store: Storage, name: str) -> list[dict] | None:
    key = f"{DONE_DIR}/{name}"
    try:
        raw = store.read(key).decode()
    except (OSError, UnicodeDecodeError):  # MissingObject too: gone since the listing
        return None
    return parse_record(name, raw)


def _read_index(store: Storage, key: str) -> pa.Table | None:
    """The saved index, or None when absent or unreadable (a cache: rebuilt from the records)."""
    try:
        table = store.read_with(key, pq.read_table)
        if "record_version" not in table.column_names:  # an index saved before object stores, or on disk
            table = table.append_column("record_version", pc.cast(table.column("record_mtime"), pa.string()))
        return table.select(INDEX_SCHEMA.names).cast(INDEX_SCHEMA)
    except MissingObject:
        return None
    except Exception as exc:  # a damaged cache: rebuilt from the records
        log.warning("%s: unreadable completion index (%s); rebuilding it from the records", store.describe(key), exc)
        return None


def _save_index(store: Storage, key: str, table: pa.Table) -> None:
    if store.version_field == "mtime_ns":  # the versions are the records' mtimes: not kept twice
        table = table.drop_columns(["record_version"])
    try:
        with store.atomic_write(key) as fh:  # on disk a temporary file fsynced and renamed in; one PUT
            pq.write_table(table, fh)
    except OSError as exc:  # a read-only store: the index is a cache, we live without it
        log.debug("cannot save the completion index %s: %s", store.describe(key), exc)
