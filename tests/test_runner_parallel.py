"""``--parallel N``: stages run side by side, each only after its inputs, with the results of one at a time."""

from __future__ import annotations

import json
import multiprocessing
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from vrkit import runner as runner_mod
from vrkit.cli.main import main
from vrkit.errors import PluginFailure, VrkitError
from vrkit.recipes import Stage
from vrkit.runner import execute, stage_folders
from vrkit.runner import stages as stage_mod
from vrkit.runner.parallel import run_ready_stages, thread_share

from test_runner import RECIPE, load

FORK = "fork" in multiprocessing.get_all_start_methods()


def stage(id_: str, *deps: str) -> Stage:
    return Stage(id=id_, kind="train", deps=tuple(deps), key=id_)


class Recorder:
    """Runs fake stages on threads, recording when each starts and ends and how many overlap.

    ``gates`` makes the order of events certain, whatever the machine's load: ``{"a": "b"}``
    holds stage ``a`` running until stage ``b`` has ended."""

    def __init__(self, gates: dict[str, str] | None = None, fail: str | None = None):
        self.pool = ThreadPoolExecutor(max_workers=8)
        self.gates, self.fail = gates or {}, fail
        self.ended: dict[str, threading.Event] = {}
        self.events: list[tuple[str, str]] = []
        self.lock = threading.Lock()
        self.running = self.most = 0

    def _ended(self, sid: str) -> threading.Event:
        with self.lock:
            return self.ended.setdefault(sid, threading.Event())

    def _body(self, s: Stage, deps: dict) -> tuple[Path, bool]:
        with self.lock:
            self.events.append(("start", s.id))
            self.running += 1
            self.most = max(self.most, self.running)
        if s.id in self.gates:
            assert self._ended(self.gates[s.id]).wait(10), f"{self.gates[s.id]} never ended"
        time.sleep(0.01)
        with self.lock:
            self.running -= 1
            self.events.append(("end", s.id))
        self._ended(s.id).set()
        if s.id == self.fail:
            raise PluginFailure(f"stage {s.id}: broken")
        return Path(s.id), True

    def submit(self, s: Stage, deps: dict):
        return self.pool.submit(self._body, s, deps)

    def order(self, kind: str) -> list[str]:
        return [i for k, i in self.events if k == kind]


def test_no_stage_starts_before_its_inputs_finish_and_never_more_than_parallel_at_once():
    stages = [stage("a"), stage("b"), stage("c", "a"), stage("d", "a", "b"), stage("e"), stage("f", "d")]
    rec, folders = Recorder(gates={"a": "b"}), {}  # b ends first, while c and d still wait for a
    run_ready_stages(stages, folders, rec.submit, 2)
    assert set(folders) == {s.id for s in stages}
    position = {("end", i): n for n, (k, i) in enumerate(rec.events) if k == "end"}
    for n, (kind, sid) in enumerate(rec.events):
        if kind == "start":
            for dep in next(s for s in stages if s.id == sid).deps:
                assert position[("end", dep)] < n, f"{sid} started before {dep} finished"
    assert rec.most == 2
    assert rec.order("start")[:2] == ["a", "b"]  # plan order among the ready


def test_a_stage_waiting_for_a_slow_one_lets_later_ready_stages_go_first():
    stages = [stage("slow"), stage("after_slow", "slow"), stage("x"), stage("y")]
    rec = Recorder(gates={"slow": "y"})
    run_ready_stages(stages, {}, rec.submit, 2)
    assert rec.order("start").index("x") < rec.order("start").index("after_slow")
    assert rec.order("start").index("y") < rec.order("start").index("after_slow")


def test_a_ready_evaluation_goes_before_the_trainings_still_waiting():
    stages = [stage("t1"), stage("t2"), stage("t3"), stage("t4"),
              Stage(id="e1", kind="evaluate", deps=("t1",), key="e1"), Stage(id="e2", kind="evaluate", deps=("t2",), key="e2")]
    rec = Recorder(gates={"t2": "e1"})  # t1 ends first; t2 runs on until e1 has had its chance
    run_ready_stages(stages, {}, rec.submit, 2)
    starts = rec.order("start")
    assert starts.index("e1") < starts.index("t3")  # t1 done: its evaluation before the next training


def test_finished_dependencies_from_before_count_and_unknown_ones_are_refused():
    rec, folders = Recorder(), {"old": Path("old")}
    run_ready_stages([stage("new", "old")], folders, rec.submit, 3)
    assert folders["new"] == Path("new")
    with pytest.raises(ValueError, match="nowhere"):
        run_ready_stages([stage("z", "nowhere")], {}, rec.submit, 2)


def test_after_a_failure_nothing_new_starts_the_running_stages_finish_and_the_failure_is_raised():
    stages = [stage("bad"), stage("slow"), stage("needs_bad", "bad"), stage("later")]
    rec, folders, heard = Recorder(gates={"slow": "heard"}, fail="bad"), {}, []  # slow runs on until the failure is heard

    def failed(s, err, running):
        heard.append((s.id, [r.id for r in running]))
        rec._ended("heard").set()

    with pytest.raises(PluginFailure, match="stage bad: broken"):
        run_ready_stages(stages, folders, rec.submit, 2, on_failure=failed)
    assert heard == [("bad", ["slow"])]  # told at once, with what it still waits for
    assert rec.order("start") == ["bad", "slow"]  # neither needs_bad nor later started after the failure
    assert "slow" in folders and "bad" not in folders  # the stage running beside it was kept


@pytest.mark.skipif(not FORK, reason="a forked pool starts in milliseconds (POSIX)")
def test_an_interrupted_run_ends_its_workers_at_once(tmp_path):
    from concurrent.futures.process import BrokenProcessPool

    from vrkit.runner.parallel import start_workers, stop_workers

    pool = start_workers(1, "fork")
    told = tmp_path / "pid"
    stage = pool.submit(_sleep_and_tell, str(told))  # a worker that ignores SIGTERM, as one in a Lightning fit
    for _ in range(1000):
        if told.exists():
            break
        time.sleep(0.01)
    stop_workers(pool)
    # The pool reaps its dead worker itself (so the process's own exit code may never be seen
    # here) and fails what it was running; a worker left to sleep out its minute times out instead.
    with pytest.raises(BrokenProcessPool):
        stage.result(timeout=10)
    pool.shutdown(wait=False, cancel_futures=True)


def test_each_worker_gets_an_equal_share_of_the_cpus():
    assert [thread_share(p, cpus=16) for p in (1, 2, 3, 16, 32)] == [16, 8, 5, 1, 1]


def _results(out: Path) -> dict:
    rows = json.loads((out / "results.json").read_text())["results"]
    return {(r["method"], r["rig"], r["split"]): r["iou"] for r in rows if r["row"] == "seed"}


@pytest.mark.skipif(not FORK, reason="forked workers keep the test's in-memory plugins (POSIX)")
def test_a_parallel_run_computes_every_stage_once_with_the_results_of_a_sequential_one(tmp_path, monkeypatch):
    monkeypatch.setattr(runner_mod, "PARALLEL_CONTEXT", "fork")
    recipe, plan = _recipe(tmp_path)
    one = execute(plan, recipe, tmp_path / "one", quiet=True)
    two = execute(plan, recipe, tmp_path / "two", quiet=True, parallel=3)
    assert sorted(two["ran"]) == sorted(one["ran"]) and two["reused"] == []
    assert all(folder for sid, folder in stage_folders(plan, tmp_path / "two").items() if sid != "report")
    a, b = _results(tmp_path / "one"), _results(tmp_path / "two")
    assert a.keys() == b.keys() and len(a) > 5
    assert all(abs(a[k] - b[k]) < 1e-5 for k in a), (a, b)
    again = execute(plan, recipe, tmp_path / "two", quiet=True, parallel=3)
    assert again["ran"] == ["report"]  # stored as a sequential run stores: all reused


def _misbehave_in_training(monkeypatch, stage_id: str, misbehave):
    """Forked workers, whose training of ``stage_id`` calls ``misbehave()``; returns the real train runner."""
    monkeypatch.setattr(runner_mod, "PARALLEL_CONTEXT", "fork")
    real = stage_mod.RUNNERS["train"]

    def train(ctx):
        if ctx.stage.id == stage_id:
            misbehave()
        return real(ctx)

    monkeypatch.setitem(stage_mod.RUNNERS, "train", train)
    return real


def _recipe(tmp_path):
    path = tmp_path / "r.yaml"
    path.write_text(RECIPE)
    return load(path)


@pytest.mark.skipif(not FORK, reason="forked workers keep the test's patches (POSIX)")
def test_a_stage_failing_in_a_worker_is_one_line_keeps_what_finished_and_resumes(tmp_path, monkeypatch):
    def blow_up():
        raise RuntimeError("the model blew up")

    real = _misbehave_in_training(monkeypatch, "train/extrinsic_aug", blow_up)
    recipe, plan = _recipe(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(PluginFailure) as err:
        execute(plan, recipe, out, quiet=True, parallel=2)
    line = str(err.value)
    assert "\n" not in line and "train/extrinsic_aug" in line and "RuntimeError: the model blew up" in line
    assert "full traceback in" in line and list((out / "logs").glob("train-*.log"))
    done = stage_folders(plan, out)
    assert done["train/extrinsic_aug"] is None and done["train/source"] is not None
    assert not list((out / "stages").glob("*/.tmp-*"))  # nothing half-written
    assert not (out / "results.json").exists()
    monkeypatch.setitem(stage_mod.RUNNERS, "train", real)
    resumed = execute(plan, recipe, out, quiet=True, parallel=2)
    assert "train/extrinsic_aug" in resumed["ran"] and "train/source" in resumed["reused"]


def test_spawned_workers_run_entry_point_plugins(tmp_path, capsys):
    """The real path: spawned workers (no fork), the installed plugins, the CLI flag."""
    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(TINY)
    out = tmp_path / "out"
    assert main(["run", str(recipe), "--out", str(out), "--parallel", "2", "--jobs", "1"]) == 0
    err = capsys.readouterr().err
    assert "train/source done in" in err and "train/oracle/pitch+4 done in" in err  # lines name their stage
    assert len(json.loads((out / "results.json").read_text())["results"]) >= 3


TINY = """
include: {recipes}/base.yaml
name: tiny
data: {{options: {{scenes: {{train: 1, val: 1, test: 1}}, frames_per_scene: 2, blocks: 1, lidar: false}}}}
rigs: {{targets: [{{perturb: {{pitch: 4}}}}]}}
train: {{batch_size: 2, max_steps: 2}}
experiments: [{{kind: source}}, {{kind: oracle}}]
outputs: {{plots: false, html: false, examples: 0}}
""".format(recipes=Path(__file__).resolve().parents[1] / "recipes")


@pytest.mark.parametrize("value", ["0", "-2"])
def test_parallel_below_one_is_refused_before_anything_runs(tmp_path, capsys, value):
    path = tmp_path / "r.yaml"
    path.write_text(TINY)
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--parallel", value]) == 2
    assert f"--parallel must be at least 1, got {value}" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def _sleep_and_tell(path: str) -> None:
    import os
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # as Lightning's trainer catches it during fit
    Path(path).write_text(str(os.getpid()))
    time.sleep(60)


def _start_pool_and_wait(path: str) -> None:
    from vrkit.runner.parallel import start_workers

    pool = start_workers(1, "fork")
    pool.submit(_sleep_and_tell, path)
    time.sleep(60)


@pytest.mark.skipif(not FORK or not sys.platform.startswith("linux"), reason="Linux's parent-death signal")
def test_a_killed_run_takes_its_workers_with_it(tmp_path):
    import os
    import signal

    told = tmp_path / "worker.pid"
    run = multiprocessing.get_context("fork").Process(target=_start_pool_and_wait, args=(str(told),))
    run.start()
    for _ in range(200):
        if told.exists() and told.read_text():
            break
        time.sleep(0.05)
    worker = int(told.read_text())
    os.kill(run.pid, signal.SIGKILL)  # no clean-up runs in the killed run
    run.join(10)
    for _ in range(100):
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    os.kill(worker, signal.SIGKILL)
    pytest.fail("the worker outlived the run that started it")


@pytest.mark.skipif(not FORK, reason="forked workers keep the test's patches (POSIX)")
def test_a_worker_killed_in_its_stage_is_one_line_naming_what_was_running(tmp_path, monkeypatch):
    import os
    import signal

    _misbehave_in_training(monkeypatch, "train/oracle/pitch+4",
                           lambda: os.kill(os.getpid(), signal.SIGKILL))  # as the out-of-memory killer would
    recipe, plan = _recipe(tmp_path)
    with pytest.raises(VrkitError) as err:
        execute(plan, recipe, tmp_path / "out", quiet=True, parallel=2)
    line = str(err.value)
    assert line.startswith("a --parallel worker process died") and "train/oracle/pitch+4" in line and "\n" not in line
    assert stage_folders(plan, tmp_path / "out")["train/oracle/pitch+4"] is None
