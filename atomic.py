"""How velheal writes files: atomically, with the user's permissions, one writer per output.

Every file the product writes goes through this module (standard library only, so that every layer, the
estimator included, may use it; it imports nothing of ours):

* :func:`write_bytes`, :func:`write_text`, :func:`replacing` (:func:`write_many`: many files, one flush)
  — a temporary file in the target's own folder,
  flushed and fsync'ed, then renamed onto the target: a reader sees the old file or the new one, never half of
  one; the temporary is removed on every failure (``BaseException`` included).
* :func:`new_folder` — a folder built under a temporary name beside the target and renamed into place; an
  existing target is never replaced (:class:`OutputConflict`).
* :func:`exclusive` — an advisory lock on an output path, so that of two commands writing the same ``--out``
  one goes ahead and the other is refused at once (:class:`OutputConflict`).

Files get mode ``0o666 & ~umask`` and folders ``0o777 & ~umask``, as ``open`` and ``mkdir`` would give them.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["OutputConflict", "exclusive", "file_mode", "file_sha256", "new_folder", "replacing", "umask",
           "write_bytes", "write_many", "write_text"]


class OutputConflict(FileExistsError):
    """An output that exists already (and is never replaced) or that another process is writing."""


def umask() -> int:
    """The process's umask, read without changing it where the system allows (Linux ``/proc``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Permission bits of a new file: what ``open(path, 'w')`` would give (``0o666 & ~umask``)."""
    return 0o666 & ~umask()


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes (hex): how outputs name the inputs they were made from."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # not supported on this platform (Windows): the rename itself is still atomic
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def replacing(path: str | os.PathLike, mode: str = "wb", *, encoding: str | None = None,
              newline: str | None = None) -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on a clean exit it replaces ``path`` atomically.

    The temporary file (``.<name>.<random>.tmp``) is removed if the body raises; ``path`` is then untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, file_mode())  # mkstemp makes 0600; an output gets the user's usual bits
        with os.fdopen(fd, mode, encoding=encoding, newline=newline) as fh:
            fd = -1
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if fd >= 0:
            os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Replace ``path`` atomically with ``data``."""
    with replacing(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def write_many(files: list[tuple[str | os.PathLike, bytes]]) -> list[Path]:
    """Replace each path of ``files`` atomically with its bytes, as :func:`write_bytes` one by one would, at the
    cost of one flush per folder instead of two per file: every temporary file is written, then all are synced
    together (``syncfs`` on Linux, one ``fsync`` each elsewhere), renamed in the given order, and each folder
    synced once. On a failure before the renames nothing is replaced and every temporary file is removed."""
    temps: list[tuple[str, Path]] = []
    try:
        for path, data in files:
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
            temps.append((tmp, path))
            os.chmod(tmp, file_mode())
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
        for folder in dict.fromkeys(path.parent for _, path in temps):
            if _syncfs(folder):
                continue
            for tmp, path in temps:
                if path.parent == folder:
                    fd = os.open(tmp, os.O_RDONLY)
                    try:
                        os.fsync(fd)
                    finally:
                        os.close(fd)
        for tmp, path in temps:
            os.replace(tmp, path)
    except BaseException:
        for tmp, _ in temps:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise
    for folder in dict.fromkeys(path.parent for _, path in temps):
        _fsync_dir(folder)
    return [path for _, path in temps]


def _syncfs(folder: Path) -> bool:
    """Flush the file system holding ``folder`` in one call (Linux ``syncfs``); False where not available."""
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        syncfs = ctypes.CDLL(None, use_errno=True).syncfs
        fd = os.open(folder, os.O_RDONLY)
    except (OSError, AttributeError):
        return False
    try:
        return syncfs(fd) == 0
    finally:
        os.close(fd)


def write_text(path: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> Path:
    """Replace ``path`` atomically with ``text`` (newlines written as given)."""
    with replacing(path, "w", encoding=encoding, newline="") as fh:
        fh.write(text)
    return Path(path)


@contextlib.contextmanager
def new_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Build a new folder at ``path``: yields a temporary folder beside it, renamed onto ``path`` on success.

    ``path`` must not exist (:class:`OutputConflict`, checked first and again at the rename, so of two writers
    one wins and the other is refused); on any failure the temporary folder is removed.
    """
    path = Path(path)
    if path.exists():
        raise OutputConflict(f"{path}: already exists (never replaced)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex}"
    tmp.mkdir()
    try:
        yield tmp
        for f in sorted(tmp.rglob("*")):
            if f.is_file():
                os.chmod(f, file_mode())
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
        try:
            if path.exists():
                raise OSError
            os.rename(tmp, path)  # onto an existing non-empty folder this fails; onto an empty one, POSIX allows
        except OSError:
            raise OutputConflict(f"{path}: already exists (another writer finished first); nothing written") \
                from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(path.parent)


def _lock_path(path: Path) -> Path:
    key = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:24]
    return Path(tempfile.gettempdir()) / f"velheal-out-{key}.lock"


@contextlib.contextmanager
def exclusive(path: str | os.PathLike) -> Iterator[None]:
    """Hold the advisory lock of output ``path`` (a lock file in the system's temporary folder, so nothing is
    put beside the output); a second holder is refused with :class:`OutputConflict`. The lock ends with the
    process, however it ends. Where ``fcntl`` is missing (Windows) this is a no-op."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    lock = _lock_path(Path(path))
    while True:
        fd = os.open(lock, os.O_RDONLY | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputConflict(f"{path}: another velheal command is writing it; try again when it ends") \
                from None
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the previous holder removed the file between our open and our lock: take the new one
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(lock)
        os.close(fd)
