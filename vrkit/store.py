"""Where stage outputs live, and how they are written so that nothing is ever half-done.

Layout (under the run's output folder, so a run is one self-contained folder and ``--only`` jobs
on a cluster share it through shared storage)::

    <out>/stages/<kind>/<slug>-<key>/     one finished stage: its files and ``done.json``
    <out>/stages/<kind>/.tmp-<slug>-<key>-<pid>-<n>/   a stage being written

A stage is written into a temporary sibling folder; ``done.json`` (id, key, timing, summary and
the size and SHA-256 of every output file) is written last and the folder is then renamed into
place, which is atomic on POSIX. A folder without ``done.json`` is never trusted, so an
interrupted run (Ctrl-C, a killed process, a full disk) leaves only a ``.tmp-*`` folder that the
next run removes and redoes. Keys come from the plan (:func:`vrkit.recipes.build_plan`): a stage
is reused exactly when everything it depends on is unchanged.

Reuse is checked: a finished folder whose ``done.json`` cannot be read, or one of whose files is
missing or differs from the size and hash ``done.json`` recorded (truncated by a full disk,
zeroed, hand-edited), is reported in one line and removed, and the stage runs again, as do the
stages that read it (:attr:`StageStore.damaged`). Hashes are computed once per file state: a file
whose size and modification time are unchanged since it was last verified is not read again.

Concurrent runs of one recipe (two terminals, or ``--only`` jobs on one output folder) share the
work: :meth:`StageStore.run` computes a stage under a lock per stage key
(``<out>/stages/.locks/<key>``, ``fcntl.flock``), so a second run waits for the first and then
reuses its finished folder. The operating system releases the lock when its holder exits or is
killed, so a dead run never blocks a live one. Where ``fcntl`` is missing (Windows), or the file
system refuses locks, runs do not wait: both compute, and the first to commit wins.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from vrkit.cache import atomic_write_text, file_lock, file_sha256
from vrkit.errors import VrkitError

__all__ = ["StageStore", "OutputError", "DONE", "slug", "stages_dir", "STAGES_DIR"]

DONE = "done.json"
#: Lock files, one per stage key; kept (empty but for the holder's pid), because removing one that
#: a waiting run has open would let a third run lock a new file of the same name at the same time.
LOCKS = ".locks"
_UNSAFE = re.compile(r"[^A-Za-z0-9_.+\-@]+")
_counter = itertools.count()


class OutputError(VrkitError, OSError):
    """The output folder cannot be written (permissions, a full disk, a file in the way)."""


#: The stage store's folder inside a run folder, unless the recipe's ``outputs.stages`` names another.
STAGES_DIR = "stages"


def stages_dir(recipe: Any, out_dir: str | os.PathLike) -> Path:
    """Where a run's stage outputs live: the recipe's ``outputs.stages``, else ``<out_dir>/stages``."""
    shared = getattr(getattr(recipe, "outputs", None), "stages", None)
    return Path(shared) if shared is not None else Path(out_dir) / STAGES_DIR


def slug(stage_id: str) -> str:
    """A file-name-safe form of a stage id: ``evaluate/source/pitch+4`` -> ``source_pitch+4``."""
    parts = stage_id.split("/")
    body = "_".join(parts[1:]) if len(parts) > 1 else parts[0]
    return _UNSAFE.sub("_", body)[:80] or "stage"


def os_error(err: OSError, where: Path | str) -> OutputError:
    reason = err.strerror or type(err).__name__
    return OutputError(f"cannot write {where}: {reason}; earlier outputs are intact")


#: (path, size, mtime_ns) of files whose hash matched, so reuse does not read them twice.
_VERIFIED: set[tuple[str, int, int]] = set()


def manifest(folder: Path) -> dict[str, dict[str, Any]]:
    """``{relative path: {"size", "sha256"}}`` of every file under ``folder`` but ``done.json``."""
    out = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path.name != DONE:
            stat = path.stat()
            out[path.relative_to(folder).as_posix()] = {"size": stat.st_size, "sha256": file_sha256(path)}
            _VERIFIED.add((str(path), stat.st_size, stat.st_mtime_ns))
    return out


class StageStore:
    """Finished stage outputs under ``root`` (``<out>/stages``), found by stage key.

    ``damaged`` holds the keys of finished folders that failed their check in this store's
    lifetime (and were removed): the executor reruns their dependents too.
    """

    def __init__(self, root: str | os.PathLike, *, warn=None):
        self.root = Path(root)
        self.damaged: set[str] = set()
        self._warn = warn or (lambda line: print(line, file=sys.stderr))

    def folder(self, kind: str, stage_id: str, key: str) -> Path:
        return self.root / kind / f"{slug(stage_id)}-{key}"

    def find(self, key: str, kind: str | None = None) -> Path | None:
        """The finished folder of the stage with ``key`` (any id: renaming reuses work), or None."""
        if not self.root.is_dir():
            return None
        pattern = f"{kind or '*'}/*-{key}"
        for path in sorted(self.root.glob(pattern)):
            if not path.name.startswith(".") and (path / DONE).is_file():
                problem = self.check(path)
                if problem is None:
                    return path
                self.damaged.add(key)
                self._warn(f"vrkit: warning: {path}: {problem}; running that stage again")
                shutil.rmtree(path, ignore_errors=True)
        return None

    def discard(self, key: str, kind: str) -> None:
        """Remove the finished folders of ``key``: the stage is about to be redone."""
        if self.root.is_dir():
            for path in self.root.glob(f"{kind}/*-{key}"):
                if not path.name.startswith("."):
                    shutil.rmtree(path, ignore_errors=True)

    def check(self, folder: Path) -> str | None:
        """Why the finished ``folder`` cannot be reused, or None when every file is as recorded."""
        try:
            record = json.loads((folder / DONE).read_text())
        except (OSError, ValueError) as err:
            return f"{DONE} cannot be read ({type(err).__name__})"
        if not isinstance(record, dict):
            return f"{DONE} is not a JSON object"
        files = record.get("files")
        if files is None:  # written before outputs were recorded: nothing to check it against
            return None
        if not isinstance(files, dict):
            return f"{DONE} has a malformed file list"
        for name, want in files.items():
            path = folder / name
            try:
                stat = path.stat()
            except OSError:
                return f"{name} is missing"
            if stat.st_size != want.get("size"):
                return f"{name} has {stat.st_size} bytes, {DONE} recorded {want.get('size')}"
            state = (str(path), stat.st_size, stat.st_mtime_ns)
            if state in _VERIFIED:
                continue
            try:
                if file_sha256(path) != want.get("sha256"):
                    return f"{name} differs from what {DONE} recorded (SHA-256)"
            except OSError as err:
                return f"{name} cannot be read ({err.strerror})"
            _VERIFIED.add(state)
        return None

    def done(self, folder: Path) -> dict[str, Any]:
        return json.loads((folder / DONE).read_text())

    def begin(self, kind: str, stage_id: str, key: str) -> Path:
        """A fresh temporary folder for the stage's outputs."""
        final = self.folder(kind, stage_id, key)
        tmp = final.parent / f".tmp-{final.name}-{os.getpid()}-{next(_counter)}"
        try:
            tmp.mkdir(parents=True)
        except OSError as err:
            raise os_error(err, final.parent) from None
        return tmp

    def commit(self, tmp: Path, kind: str, stage_id: str, key: str, record: dict[str, Any]) -> Path:
        """Write ``done.json`` into ``tmp`` and move it into place; return the final folder."""
        final = self.folder(kind, stage_id, key)
        try:
            files = manifest(tmp)
            atomic_write_text(tmp / DONE, json.dumps({"id": stage_id, "kind": kind, "key": key, **record, "files": files}, indent=2))
            if final.is_dir() and not (final / DONE).is_file():  # debris without a marker is never trusted
                shutil.rmtree(final)
            os.rename(tmp, final)
        except OSError as err:
            if final.is_dir() and (final / DONE).is_file():  # another job finished the same stage first
                shutil.rmtree(tmp, ignore_errors=True)
                return final
            shutil.rmtree(tmp, ignore_errors=True)
            raise os_error(err, final) from None
        return final

    def abort(self, tmp: Path) -> None:
        shutil.rmtree(tmp, ignore_errors=True)

    @contextlib.contextmanager
    def lock(self, key: str, stage_id: str = "") -> Iterator[bool]:
        """Hold the lock of the stage ``key`` for the ``with`` block (:func:`vrkit.cache.file_lock`);
        yields whether another run held it first (this one waited, logging one line)."""
        path = self.root / LOCKS / key

        def waiting(holder: str) -> None:
            self._warn(f"vrkit: stage {stage_id or key} is being computed by another run (pid {holder}); "
                       f"waiting for it, to reuse its result (lock {path})")

        held = contextlib.ExitStack()
        try:
            waited = held.enter_context(file_lock(path, waiting))
        except OSError as err:
            raise os_error(err, path.parent) from None
        with held:
            yield waited

    def run(self, kind: str, stage_id: str, key: str, body: Callable[[Path], dict[str, Any]]) -> tuple[Path, bool]:
        """The stage's finished folder, computed once however many runs ask for it at the same time.

        Under the stage's lock: a finished, intact folder of ``key`` (another run's, if this one
        waited) is returned as it is; otherwise ``body(tmp)`` writes the outputs into a fresh
        temporary folder and returns the ``done.json`` record, and the folder is committed. If
        ``body`` raises, nothing is kept and the lock is released for the next run to try.

        Returns:
            ``(folder, computed)``: ``computed`` is False when the folder was already finished.
        """
        with self.lock(key, stage_id):
            found = self.find(key, kind)
            if found is not None:
                return found, False
            tmp = self.begin(kind, stage_id, key)
            try:
                record = body(tmp)
            except BaseException:
                self.abort(tmp)
                raise
            return self.commit(tmp, kind, stage_id, key, record), True

    def clean_stale(self, max_age_s: float = 0.0) -> int:
        """Remove temporary folders left by interrupted runs of this machine's dead processes."""
        removed = 0
        if not self.root.is_dir():
            return 0
        for tmp in self.root.glob("*/.tmp-*"):
            pid = tmp.name.rsplit("-", 2)[-2]
            if pid.isdigit() and _alive(int(pid)) and int(pid) != os.getpid():
                continue  # a concurrent job (same machine) is still writing it
            if time.time() - tmp.stat().st_mtime < max_age_s:
                continue
            shutil.rmtree(tmp, ignore_errors=True)
            removed += 1
        return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
