"""Concurrent runs share the stage store: a stage is computed once, under a lock its holder's death releases."""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from pathlib import Path

import pytest

from vrkit.runner import execute, stage_folders
from vrkit.runner import stages as stage_mod
from vrkit import cache as cache_mod
from vrkit.store import DONE, LOCKS, StageStore

from test_runner import RECIPE, load

# Forked workers inherit the test's state (the in-memory plugin registry, a patched stage) and
# start in milliseconds; file locks need fcntl.
pytestmark = pytest.mark.skipif(cache_mod.fcntl is None or "fork" not in multiprocessing.get_all_start_methods(),
                                reason="needs fcntl and fork (POSIX)")
FORK = multiprocessing.get_context("fork") if "fork" in multiprocessing.get_all_start_methods() else None


def _stage(root: Path, holding=None, hold_s: float = 0.0) -> None:
    """Compute the tiny stage ``k1`` through the store; write what this process saw to ``<root>/<pid>.json``."""
    log = root / "log.txt"
    store = StageStore(root / "stages", warn=lambda line: _append(log, line))

    def body(tmp: Path) -> dict:
        _append(root / "bodies.txt", str(os.getpid()))
        if holding is not None:
            holding.set()
        time.sleep(hold_s)
        (tmp / "answer.txt").write_text("42")
        return {"summary": {"answer": 42}}

    folder, computed = store.run("train", "train/tiny", "k1", body)
    (root / f"{os.getpid()}.json").write_text(json.dumps({"computed": computed, "answer": (folder / "answer.txt").read_text()}))


def _append(path: Path, line: str) -> None:
    with open(path, "a") as f:
        f.write(line + "\n")


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def test_a_second_process_waits_for_the_stage_and_reuses_it(tmp_path):
    holding = FORK.Event()
    first = FORK.Process(target=_stage, args=(tmp_path, holding, 1.0))
    first.start()
    assert holding.wait(20), "the first process never started the stage"
    second = FORK.Process(target=_stage, args=(tmp_path,))
    second.start()  # the first holds the lock for another second: the second must wait
    for p in (first, second):
        p.join(30)
        assert p.exitcode == 0
    assert len(_lines(tmp_path / "bodies.txt")) == 1  # the stage body ran once
    seen = {p.pid: json.loads((tmp_path / f"{p.pid}.json").read_text()) for p in (first, second)}
    assert seen[first.pid] == {"computed": True, "answer": "42"}
    assert seen[second.pid] == {"computed": False, "answer": "42"}
    (line,) = _lines(tmp_path / "log.txt")  # one line, from the run that waited
    assert f"stage train/tiny is being computed by another run (pid {first.pid}); waiting for it" in line
    assert json.loads(next((tmp_path / "stages" / "train").glob("*-k1")).joinpath(DONE).read_text())["summary"] == {"answer": 42}


def test_a_lock_held_by_a_killed_process_does_not_block(tmp_path):
    holding = FORK.Event()
    dying = FORK.Process(target=_stage, args=(tmp_path, holding, 600.0))
    dying.start()
    assert holding.wait(20)
    dying.kill()  # SIGKILL inside the stage body: no cleanup of its own runs
    dying.join(10)
    store = StageStore(tmp_path / "stages")
    assert (tmp_path / "stages" / LOCKS / "k1").is_file() and list((tmp_path / "stages" / "train").glob(".tmp-*"))
    with store.lock("k1") as waited:  # the kernel released the dead holder's lock: no wait
        assert waited is False
    _stage(tmp_path)
    assert json.loads((tmp_path / f"{os.getpid()}.json").read_text()) == {"computed": True, "answer": "42"}
    assert len(_lines(tmp_path / "bodies.txt")) == 2 and not _lines(tmp_path / "log.txt")
    assert store.clean_stale() == 1  # the dead run's half-written folder goes


def test_a_failed_stage_releases_the_lock_and_keeps_nothing(tmp_path):
    store = StageStore(tmp_path / "stages")

    def broken(tmp: Path) -> dict:
        (tmp / "half.txt").write_text("half")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        store.run("train", "train/tiny", "k1", broken)
    assert store.find("k1") is None and not list((tmp_path / "stages" / "train").glob("*"))
    def works(tmp: Path) -> dict:
        (tmp / "a.txt").write_text("a")
        return {}

    folder, computed = store.run("train", "train/tiny", "k1", works)
    assert computed and (folder / "a.txt").read_text() == "a"


def test_without_fcntl_runs_do_not_wait(tmp_path, monkeypatch):
    monkeypatch.setattr(cache_mod, "fcntl", None)
    store = StageStore(tmp_path / "stages")
    with store.lock("k1") as waited, store.lock("k1") as again:
        assert waited is False and again is False
    assert not (tmp_path / "stages" / LOCKS).exists()


def _run(recipe_file: Path, out: Path, start) -> None:
    import torch

    torch.set_num_threads(1)  # two runs on shared cores
    recipe, plan = load(recipe_file, OVERRIDES)
    start.wait(20)
    summary = execute(plan, recipe, out, quiet=True)
    (out.parent / f"{os.getpid()}.json").write_text(json.dumps(dict(summary)))


OVERRIDES = ["experiments=[{kind: source}]", "rigs.sweeps=[{pitch: [4]}]", "data.options.num_frames=2"]


def test_two_runs_of_one_recipe_compute_each_stage_once(tmp_path, monkeypatch):
    recipe_file = tmp_path / "r.yaml"
    recipe_file.write_text(RECIPE)
    real = stage_mod.RUNNERS["prepare"]

    def slow_prepare(ctx):  # long enough that the two runs meet at a lock
        time.sleep(0.3)
        return real(ctx)

    monkeypatch.setitem(stage_mod.RUNNERS, "prepare", slow_prepare)
    out = tmp_path / "out"
    start = FORK.Barrier(2)
    runs = [FORK.Process(target=_run, args=(recipe_file, out, start)) for _ in range(2)]
    for p in runs:
        p.start()
    for p in runs:
        p.join(120)
        assert p.exitcode == 0
    a, b = (json.loads((tmp_path / f"{p.pid}.json").read_text()) for p in runs)
    recipe, plan = load(recipe_file, OVERRIDES)
    stages = {s.id for s in plan if s.kind != "report"}
    computed = [s for s in a["ran"] + b["ran"] if s != "report"]
    assert sorted(computed) == sorted(stages)  # each stage computed once, by one run or the other
    assert set(a["ran"] + a["reused"]) == set(b["ran"] + b["reused"]) == stages | {"report"}
    assert all(stage_folders(plan, out)[s] for s in stages)
    assert len(json.loads((out / "results.json").read_text())["results"]) == 2
