"""Where stage outputs live, and how they are written so that nothing is ever half-done.

Layout (under the run's output folder, so a run is one self-contained folder and ``--only`` jobs
on a cluster share it through shared storage)::

    <out>/stages/<kind>/<slug>-<key>/     one finished stage: its files and ``done.json``
    <out>/stages/<kind>/.tmp-<slug>-<key>-<pid>-<n>/   a stage being written

A stage is written into a temporary sibling folder; ``done.json`` (id, key, timing, summary) is
written last and the folder is then renamed into place, which is atomic on POSIX. A folder
without ``done.json`` is never trusted, so an interrupted run (Ctrl-C, a killed process, a full
disk) leaves only a ``.tmp-*`` folder that the next run removes and redoes. Keys come from the
plan (:func:`vrkit.recipes.build_plan`): a stage is reused exactly when everything it depends on
is unchanged.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import time
from pathlib import Path
from typing import Any

from vrkit.cache import atomic_write_text
from vrkit.errors import VrkitError

__all__ = ["StageStore", "OutputError", "DONE", "slug"]

DONE = "done.json"
_UNSAFE = re.compile(r"[^A-Za-z0-9_.+\-@]+")
_counter = itertools.count()


class OutputError(VrkitError, OSError):
    """The output folder cannot be written (permissions, a full disk, a file in the way)."""


def slug(stage_id: str) -> str:
    """A file-name-safe form of a stage id: ``evaluate/source/pitch+4`` -> ``source_pitch+4``."""
    parts = stage_id.split("/")
    body = "_".join(parts[1:]) if len(parts) > 1 else parts[0]
    return _UNSAFE.sub("_", body)[:80] or "stage"


def os_error(err: OSError, where: Path | str) -> OutputError:
    reason = err.strerror or type(err).__name__
    return OutputError(f"cannot write {where}: {reason}; earlier outputs are intact")


class StageStore:
    """Finished stage outputs under ``root`` (``<out>/stages``), found by stage key."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def folder(self, kind: str, stage_id: str, key: str) -> Path:
        return self.root / kind / f"{slug(stage_id)}-{key}"

    def find(self, key: str, kind: str | None = None) -> Path | None:
        """The finished folder of the stage with ``key`` (any id: renaming reuses work), or None."""
        if not self.root.is_dir():
            return None
        pattern = f"{kind or '*'}/*-{key}"
        for path in sorted(self.root.glob(pattern)):
            if not path.name.startswith(".") and (path / DONE).is_file():
                return path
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
            atomic_write_text(tmp / DONE, json.dumps({"id": stage_id, "kind": kind, "key": key, **record}, indent=2))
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
