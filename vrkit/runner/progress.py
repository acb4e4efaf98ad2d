"""Progress lines: which stage (i/n), how far within it, and the estimated time left.

Estimates use the durations of stages finished in this run (per kind; the overall mean for a
kind not seen yet) and, for stages already done in earlier runs, the seconds recorded in their
``done.json``. Training shows Lightning's own progress bar in addition.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from typing import TextIO

__all__ = ["Progress", "format_seconds"]


def format_seconds(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f}s"
    if seconds < 3600:
        return f"{int(seconds // 60)}m{int(seconds % 60):02d}s"
    return f"{int(seconds // 3600)}h{int(seconds % 3600 // 60):02d}m"


#: Rough first guesses (seconds) per kind before anything was measured.
_GUESS = {"prepare": 5.0, "fit": 60.0, "transform": 20.0, "train": 120.0, "evaluate": 2.0, "report": 5.0}


class Progress:
    """Prints one line per stage start/finish and throttled in-stage updates to ``stream``."""

    def __init__(self, kinds: list[str], stream: TextIO | None = None, quiet: bool = False, parallel: int = 1):
        # Kinds of the stages not finished yet, counted: under ``--parallel`` stages finish out of
        # plan order (evaluations first), so "the first i are done" would drop the wrong ones.
        self.pending = Counter(kinds)
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self.parallel = max(1, parallel)  # stages running at once (``--parallel``)
        self.durations: dict[str, list[float]] = {}  # measured in this run
        self.earlier: dict[str, list[float]] = {}  # recorded by earlier runs (``done.json``)
        self.total = len(kinds)
        self.started = 0
        self._last = 0.0
        self._start = 0.0
        self._stage = ""

    def recorded(self, kind: str, seconds: float) -> None:
        """A stage of ``kind`` that an earlier run finished in ``seconds``: a better first guess than
        :data:`_GUESS` (a CVT training takes minutes, not two), until this run measures its own."""
        self.earlier.setdefault(kind, []).append(float(seconds))

    def _estimate(self, kind: str) -> float:
        seen = self.durations.get(kind) or self.earlier.get(kind)
        if seen:
            return sum(seen) / len(seen)
        return _GUESS.get(kind, 30.0)

    def remaining(self) -> float:
        return sum(n * self._estimate(k) for k, n in self.pending.items()) / self.parallel

    def _print(self, text: str) -> None:
        if not self.quiet:
            print(text, file=self.stream, flush=True)

    def start(self, stage_id: str, kind: str) -> None:
        self._stage, self._start, self._last = stage_id, time.perf_counter(), 0.0
        self.started += 1
        self._print(f"[{self.started}/{self.total}] {stage_id} ... (about {format_seconds(self.remaining())} left)")

    def task(self, name: str) -> None:
        """Start work that is not a stage (it has no number): ``update`` then reports under ``name``."""
        self._stage, self._start, self._last = name, time.perf_counter(), 0.0

    def update(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if now - self._last < 5.0 and done < total:
            return
        self._last = now
        elapsed = now - self._start
        eta = elapsed / max(done, 1) * (total - done)
        self._print(f"    {self._stage}: {done}/{total} ({100 * done / max(total, 1):.0f}%, {format_seconds(eta)} left in this stage)")

    def finish(self, kind: str, seconds: float, note: str = "", stage_id: str = "") -> None:
        """``stage_id``: name the stage in the line, where stages run side by side."""
        self.durations.setdefault(kind, []).append(seconds)
        self.pending[kind] = max(0, self.pending[kind] - 1)
        self._print(f"    {stage_id + ' ' if stage_id else ''}done in {format_seconds(seconds)}{(' - ' + note) if note else ''}")
