"""A folder on a POSIX file system: today's layout and bytes, durable by fsync and rename.

Also the two disk mechanisms the rest of the package and the node cache share: `flock` (one
exclusive advisory lock of a guard file, the only way processes on one disk decide together) and
the durable write (`LocalStorage.atomic_write`: a temporary file beside the target, fsynced,
renamed in, the folder fsynced). On disk every write through this layer moves the file's mtime
strictly forward, so a compare-and-swap never mistakes a newer file written within one clock
tick for the one the caller read.
"""

from __future__ import annotations

import fcntl  # POSIX only, like the rest of the pipeline
import hashlib
import json
import logging
import os
import shutil
import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from .base import AppendedFile, Stamp, Storage
from .errors import LeaseHeld, LeaseLost, MissingObject, ObjectExists, VersionMismatch

log = logging.getLogger(__name__)

LOCK_FILE = ".lock"  # the writer lock of an artifact (`LocalStorage.lock`; a lease's key elsewhere)
CLEAR_TRASH_PREFIX = ".deleting-"  # the folder a clear moves an artifact's files into before it deletes them


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a directory entry (a file created or renamed into `path`) durable."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems do not fsync directories
        pass
    finally:
        os.close(fd)


@contextmanager
def flock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive `flock` of the guard file `path` (created if absent, never deleted: a
    guard unlinked while another process waits on it would let two holders in)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


_ASIDE = ".old"  # `.<name>.old<pid>`: a folder moved aside while `staged_folder` replaces it


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _temporary(path: Path) -> Path:
    # one temporary name per writer (pid, thread): a write interrupted before its rename leaves a
    # file that the same writer's next write of this key replaces, never a growing litter
    return path.with_name(f".{path.name}.tmp{os.getpid()}.{threading.get_ident()}")


class LocalStorage(Storage):
    """A folder on a POSIX file system: today's layout and bytes, durable by fsync and rename."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.url = str(self.root)

    def describe(self, key: str = "") -> str:
        return str(self.root / key) if key else str(self.root)

    def path(self, key: str) -> Path:
        return self.root / key if key else self.root

    @staticmethod
    def _stamp(st: os.stat_result) -> Stamp:
        return Stamp(int(st.st_size), str(int(st.st_mtime_ns)), int(st.st_mtime_ns))

    def read(self, key: str) -> bytes:
        try:
            return self.path(key).read_bytes()
        except FileNotFoundError:
            raise MissingObject(f"{self.describe(key)}: not found") from None

    def read_stamped(self, key: str) -> tuple[bytes, Stamp]:
        try:
            with open(self.path(key), "rb") as fh:
                return fh.read(), self._stamp(os.fstat(fh.fileno()))
        except FileNotFoundError:
            raise MissingObject(f"{self.describe(key)}: not found") from None

    def read_range(self, key: str, start: int, length: int) -> bytes:
        try:
            fd = os.open(self.path(key), os.O_RDONLY)
        except FileNotFoundError:
            raise MissingObject(f"{self.describe(key)}: not found") from None
        try:
            return os.pread(fd, length, start)
        finally:
            os.close(fd)

    def stat(self, key: str) -> Stamp | None:
        try:
            return self._stamp(os.stat(self.path(key)))
        except FileNotFoundError:
            return None

    def modified(self, key: str) -> float | None:
        try:
            return os.stat(self.path(key)).st_mtime
        except FileNotFoundError:
            return None

    @contextmanager
    def _staging(self, key: str) -> Iterator[tuple[IO[bytes], Path]]:
        """A temporary file beside `key` to write the new bytes into; on a clean exit it is
        fsynced and its mtime is after the current file's (see the module doc), not yet visible
        under `key`; on an exception it is removed."""
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _temporary(path)
        try:
            with open(tmp, "wb") as fh:
                yield fh, tmp
                fh.flush()
                os.fsync(fh.fileno())
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        try:
            before = os.stat(path).st_mtime_ns
        except FileNotFoundError:
            before = None
        if before is not None and os.stat(tmp).st_mtime_ns <= before:
            os.utime(tmp, ns=(before + 1, before + 1))

    @contextmanager
    def atomic_write(self, key: str) -> Iterator[IO[bytes]]:
        with self._staging(key) as (fh, tmp):
            yield fh
        os.replace(tmp, self.path(key))
        fsync_dir(self.path(key).parent)

    def put(self, key: str, data: bytes) -> Stamp:
        with self.atomic_write(key) as fh:
            fh.write(data)
        return self._stamp(os.stat(self.path(key)))

    def put_file(self, key: str, local: Path) -> Stamp:
        local = Path(local)
        target = self.path(key)
        if local.parent.resolve() == target.parent.resolve() or _same_device(local, target.parent):
            target.parent.mkdir(parents=True, exist_ok=True)
            _fsync(local)  # durable before it is visible under its name
            os.replace(local, target)  # staged on the same file system: a rename, no copy
            fsync_dir(target.parent)
        else:
            with self.atomic_write(key) as fh, open(local, "rb") as src:
                while block := src.read(1 << 22):
                    fh.write(block)
        return self._stamp(os.stat(target))

    def create(self, key: str, data: bytes) -> Stamp:
        with self._staging(key) as (fh, tmp):
            fh.write(data)
        try:
            os.link(tmp, self.path(key))  # fails when the name exists: create-if-absent
        except FileExistsError:
            raise ObjectExists(f"{self.describe(key)}: already exists") from None
        finally:
            tmp.unlink(missing_ok=True)
        fsync_dir(self.path(key).parent)
        return self._stamp(os.stat(self.path(key)))

    def _guard(self, key: str):
        path = self.path(key)
        return flock(path.with_name(f".{path.name}.guard"))

    def swap(self, key: str, data: bytes, expected: Stamp) -> Stamp:
        with self._guard(key):  # every swap of this key decides under one flock
            now = self.stat(key)
            if now is None:
                raise MissingObject(f"{self.describe(key)}: gone before it could be replaced")
            if now != expected:
                raise VersionMismatch(f"{self.describe(key)}: changed since it was read")
            return self.put(key, data)

    def list(self, prefix: str = "") -> dict[str, Stamp]:
        base = self.path(prefix)
        out: dict[str, Stamp] = {}
        if base.is_file():
            st = base.stat()
            return {prefix: self._stamp(st)}
        for folder, dirs, files in os.walk(base):
            dirs.sort()
            rel = os.path.relpath(folder, self.root)
            for name in sorted(files):
                try:
                    st = os.stat(os.path.join(folder, name))
                except FileNotFoundError:
                    continue
                out[name if rel == "." else f"{rel}/{name}".replace(os.sep, "/")] = self._stamp(st)
        return out

    def delete(self, key: str) -> None:
        self.path(key).unlink(missing_ok=True)

    def any_under(self, prefix: str) -> bool:
        return self.path(prefix).is_dir()

    def list_dir(self, prefix: str = "") -> tuple[list[str], list[str]]:
        try:
            children = sorted(os.scandir(self.path(prefix)), key=lambda e: e.name)
        except (FileNotFoundError, NotADirectoryError):
            return [], []
        return [e.name for e in children if not e.is_dir()], [e.name for e in children if e.is_dir()]

    def zarr_store(self, key: str = "", read_only: bool = False):
        import zarr

        return zarr.storage.LocalStore(self.path(key), read_only=read_only)

    # ----------------------------------------------------------------- what an artifact needs

    version_field = "mtime_ns"
    entries = "files"

    def root_is_file(self) -> bool:
        return self.root.exists() and not self.root.is_dir()

    def version_of(self, stamp: Stamp) -> int:
        return int(stamp.version)

    def where(self, key: str = "") -> Path:
        return self.path(key)

    def read_with(self, key: str, from_file: Callable, from_bytes: Callable | None = None):
        path = self.path(key)
        if not path.exists():
            raise MissingObject(f"{self.describe(key)}: not found")
        return from_file(str(path))

    @contextmanager
    def staged_folder(self, key: str, last: tuple[str, ...] = ()) -> Iterator[Path]:
        """The folder is written under a temporary name beside `key`, its files and itself
        fsynced, then renamed in; a folder already at `key` is moved aside first and removed once
        the new one is in (`restore_folder` puts it back after a kill in between)."""
        final = self.path(key)
        tmp = final.with_name(f".{final.name}.tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        yield tmp
        for path in sorted(tmp.rglob("*"), key=lambda p: p.is_dir()):  # files, then their folders
            _fsync(path)
        _fsync(tmp)
        aside = final.with_name(f".{final.name}{_ASIDE}{os.getpid()}")
        if final.exists():  # the same folder again: the old copy stays until the new one is in
            shutil.rmtree(aside, ignore_errors=True)
            os.rename(final, aside)
        os.replace(tmp, final)
        fsync_dir(final.parent)
        shutil.rmtree(aside, ignore_errors=True)

    def copy_in(self, key: str, local) -> Stamp:
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _temporary(path)
        shutil.copyfile(local, tmp)
        _fsync(tmp)
        os.replace(tmp, path)
        fsync_dir(path.parent)
        return self._stamp(os.stat(path))

    def work_folder(self, key: str) -> Path:
        return self.path(key)

    def appendable(self, key: str) -> AppendedFile:
        return AppendedFile(self.path(key))

    def open_reader(self, key: str) -> FileReader:
        return FileReader(os.open(self.path(key), os.O_RDONLY))

    def restore_folder(self, key: str, marker: str) -> bool:
        final = self.path(key)
        for aside in sorted(final.parent.glob(f".{final.name}{_ASIDE}*")):
            if (aside / marker).exists() and not final.exists():
                os.rename(aside, final)
                return True
        return False

    def sha256(self, key: str, chunk: int = 1 << 20) -> str:
        h = hashlib.sha256()
        try:
            with open(self.path(key), "rb") as fh:
                for block in iter(lambda: fh.read(chunk), b""):
                    h.update(block)
        except FileNotFoundError:
            raise MissingObject(f"{self.describe(key)}: not found") from None
        return h.hexdigest()

    def stamps(self, keys: Iterable[str]) -> dict[str, Stamp | None]:
        out: dict[str, Stamp | None] = {}
        for key in keys:  # one stat per file: a listing of a large tree would cost more
            try:
                out[key] = self._stamp(os.stat(os.path.join(self.url, key)))
            except OSError:
                out[key] = None
        return out

    def identity(self) -> str:
        return str(self.root.resolve())

    def folder_version(self, prefix: str) -> int | None:
        try:
            return os.stat(self.path(prefix)).st_mtime_ns
        except FileNotFoundError:
            return None

    def fsync(self, key: str, up_to=None) -> None:
        path = self.path(key)
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        stop = Path(up_to) if up_to is not None else path.parent
        folder = path.parent
        while True:
            fsync_dir(folder)
            if folder == stop or folder == folder.parent or stop not in folder.parents:
                break
            folder = folder.parent

    def flush(self, prefix: str = "") -> None:
        fsync_dir(self.path(prefix))

    def clear(self, keep: Callable[[str], bool], commit: str, first: str = "") -> None:
        """The clear cannot be left half done: `commit` (artifact.json) moves first, in one atomic
        rename, into a trash folder inside the root, which from then on is no artifact at all;
        everything else follows by rename (a symbolic link moves as a link, never followed), then
        the trash goes. A clear interrupted at any point is finished by `finish_clear`."""
        trash = self.root / f"{CLEAR_TRASH_PREFIX}{os.getpid()}-{time.time_ns()}"
        trash.mkdir()
        if (self.root / commit).exists():
            os.rename(self.root / commit, trash / commit)
        self.finish_clear(keep, commit)

    def finish_clear(self, keep: Callable[[str], bool], commit: str) -> None:
        """Empty a committed trash (one holding `commit`), then drop every trash folder."""
        root = self.root
        if not root.is_dir():
            return
        trashes = [
            c for c in root.iterdir() if c.name.startswith(CLEAR_TRASH_PREFIX) and c.is_dir() and not c.is_symlink()
        ]
        if not trashes:
            return
        committed = [t for t in trashes if (t / commit).exists()]
        if committed:  # the commit file was moved out: the rest of the folder goes after it
            for child in root.iterdir():
                if not keep(child.name) and child not in trashes:
                    os.rename(child, committed[0] / child.name)
        for trash in trashes:
            shutil.rmtree(trash)  # never follows a symbolic link inside

    def lock(self, prefix: str = "", heartbeat_s: float = 10.0, stale_after_s: float = 120.0) -> FileLock:
        return FileLock(self.path(prefix) / LOCK_FILE, heartbeat_s, stale_after_s)


def pread_into(fd: int, buffer: memoryview, offset: int, where: str) -> None:
    """Fill `buffer` from file offset `offset`, looping over short reads."""
    done = 0
    while done < len(buffer):
        n = os.preadv(fd, [buffer[done:]], offset + done)
        if n == 0:
            raise OSError(f"{where}: file ends {len(buffer) - done} bytes early; the shard is truncated, re-extract")
        done += n


class FileReader:
    """An open file read by ranges (one `pread` each); `close` closes the descriptor. `identity`
    (inode, size, mtime) changes when the file is replaced."""

    def __init__(self, fd: int):
        self.fd = fd
        st = os.fstat(fd)
        self.size = int(st.st_size)
        self.identity = (st.st_ino, st.st_size, st.st_mtime_ns)

    def pread(self, length: int, offset: int) -> bytes:
        return os.pread(self.fd, length, offset)

    def read_into(self, buffer: memoryview, offset: int, where: str) -> None:
        pread_into(self.fd, buffer, offset, where)

    def close(self) -> None:
        os.close(self.fd)


def _same_device(a: Path, folder: Path) -> bool:
    try:
        while not folder.exists():
            folder = folder.parent
        return os.stat(a).st_dev == os.stat(folder).st_dev
    except OSError:
        return False


# --------------------------------------------------------------------------- the writer lock on disk


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return pid > 0
    return True


def _process_start(pid: int) -> str | None:
    """When process `pid` started (clock ticks since boot, /proc), to tell a reused pid apart."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


class FileLock:
    """One writer per folder on disk: the `.lock` file names its holder (host, pid, start, a token).

    Every decision on the lock — create it, judge it stale, take it over, release it — is made
    under an exclusive `flock` of a guard file beside it (`.lock.guard`, never deleted), so two
    runs can never both win; the lock file itself is always written whole (a temporary file
    renamed over it), so no reader sees it empty. A holder on this host is stale only when its
    process is gone (a stopped or slow process keeps its lock, whatever its heartbeat says); a
    holder on another host, only when its heartbeat (touched every `heartbeat_s`) is older than
    `stale_after_s`. Unreadable lock contents are taken over with a warning.
    """

    def __init__(self, path: Path, heartbeat_s: float = 10.0, stale_after_s: float = 120.0):
        self.path = Path(path)
        self.guard_path = self.path.with_name(f"{self.path.name}.guard")
        self.heartbeat_s = heartbeat_s
        self.stale_after_s = stale_after_s
        self.token = f"{socket.gethostname()}-{os.getpid()}-{time.time_ns()}-{threading.get_ident()}"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def holder(self) -> dict | None:
        """The lock's holder as recorded, or None when there is no lock or its contents are unreadable."""
        try:
            body = json.loads(self.path.read_text())
        except (OSError, ValueError):  # ValueError: bad JSON or bad UTF-8
            return None
        return body if isinstance(body, dict) else None

    def _is_stale(self, holder: dict | None) -> bool:
        if holder is None:  # unreadable: always written whole, so this is damage, not a writer at work
            return True
        pid = holder.get("pid")
        if not isinstance(pid, int) or isinstance(pid, bool):
            return True
        if holder.get("host") == socket.gethostname():
            if not _pid_alive(pid):
                return True
            started = holder.get("process_start")
            return started is not None and _process_start(pid) not in (None, started)  # pid reused
        try:
            age = time.time() - self.path.stat().st_mtime
        except FileNotFoundError:
            return True
        return age > self.stale_after_s

    def acquire(self) -> FileLock:
        me = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "process_start": _process_start(os.getpid()),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "started_unix": time.time(),
            "token": self.token,
        }
        with flock(self.guard_path):
            if self.path.exists() or self.path.is_symlink():
                holder = self.holder()
                if not self._is_stale(holder):
                    raise LeaseHeld(
                        f"{self.path.parent}: another run is writing this artifact (host "
                        f"{holder.get('host')}, pid {holder.get('pid')}, started {holder.get('started')}). "
                        f"Wait for it, or if that run is gone, delete {self.path}."
                    )
                log.warning("taking over stale lock %s (holder %s)", self.path, holder)
            LocalStorage(self.path.parent).put(self.path.name, json.dumps(me).encode())
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()
        return self

    def _mine(self) -> bool:
        holder = self.holder()
        return holder is not None and holder.get("token") == self.token

    def renew(self) -> bool:
        """One heartbeat: touch the lock file while it still names this run. False once it does not."""
        if not self._mine():
            log.error("%s: this run no longer holds the lock (holder now %s)", self.path, self.holder())
            return False
        try:
            os.utime(self.path)
        except FileNotFoundError:
            return False
        return True

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            if not self.renew():
                return

    def ensure_held(self) -> None:
        """Raise `LeaseLost` when another run took this folder's lock over."""
        if self._thread is not None and not self._mine():
            raise LeaseLost(f"{self.path}: another run took this artifact's lock over; this run stopped writing")

    def release(self) -> None:
        self._stop.set()
        with flock(self.guard_path):
            if self._mine():
                self.path.unlink(missing_ok=True)
