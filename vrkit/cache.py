"""Content-addressed caching and atomic writes, shared by renders, stage outputs and reports.

Nothing vrkit writes is ever half-written: every file goes to a temporary sibling first and is
moved into place with ``os.replace``, which is atomic on POSIX and Windows. Work that two runs
could do at once (a stage, a scene's frames) is done under :func:`file_lock`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

try:
    import fcntl
except ImportError:  # not POSIX: no locks (see file_lock)
    fcntl = None  # type: ignore[assignment]

__all__ = ["cache_root", "stable_hash", "atomic_path", "atomic_write_bytes", "atomic_write_text", "file_lock"]

#: Environment variable overriding where caches live (shared storage on a cluster, say).
CACHE_ENV = "VRKIT_CACHE"


def cache_root() -> Path:
    """The cache folder: ``$VRKIT_CACHE`` or ``~/.cache/vrkit``."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "vrkit")


def _canonical(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.dtype.str, "shape": list(obj.shape), "data": obj.tolist()}
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, float):
        return float.hex(obj)  # exact: 0.1 + 0.2 and 0.3 must not collide or differ by formatting
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "to_dict"):
        return {"__type__": type(obj).__name__, **_canonical(obj.to_dict())}
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    raise TypeError(f"stable_hash: cannot hash a {type(obj).__name__}; give plain data or an object with to_dict()")


def stable_hash(obj: Any, length: int = 16) -> str:
    """A hex digest of ``obj`` that is the same in every process and on every machine.

    Dict order does not matter; floats are hashed exactly; objects with ``to_dict()`` (rigs, grids)
    hash by value.

    Example:
        >>> stable_hash({"b": 1, "a": [1.5, "x"]}) == stable_hash({"a": [1.5, "x"], "b": 1})
        True
    """
    text = json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes (hex), read in 1 MB blocks; OSError as ``open`` raises it."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success move it onto ``path``, else delete it.

    Example:
        >>> import tempfile, pathlib
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "out.txt"
        >>> with atomic_path(target) as tmp:
        ...     _ = tmp.write_text("done")
        >>> target.read_text()
        'done'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp creates files private (0600); what vrkit writes gets the usual permissions
        if tmp.exists():
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


@contextlib.contextmanager
def file_lock(path: str | os.PathLike, waiting: Callable[[str], None] | None = None) -> Iterator[bool]:
    """Hold an exclusive ``fcntl.flock`` on ``path`` (created if missing) for the ``with`` block.

    Yields whether another holder had it first; then ``waiting(holder_pid)`` was called once
    before this one waited. The operating system releases the lock when its holder exits or is
    killed, so a dead run never blocks a live one. The file is kept, holding the holder's pid:
    removing it while a waiter has it open would let a third process lock a new file of the same
    name at the same time. Without ``fcntl`` (Windows), or where the file system refuses locks
    (some network mounts), it yields False at once and nothing is locked.

    Raises:
        OSError: the lock file cannot be created (as ``os.open`` raises it).
    """
    if fcntl is None:
        yield False
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        locked, waited = True, False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            waited = True
            if waiting is not None:
                waiting(os.pread(fd, 32, 0).decode(errors="replace").strip() or "?")
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            locked = False
        if locked:  # for the line a waiting process logs
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield waited
    finally:
        os.close(fd)  # releases the lock
