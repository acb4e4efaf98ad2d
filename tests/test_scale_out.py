"""Scaling out: Lightning DDP inside a training stage, torchrun ranks, the Ray executor, GPUs per worker.

The end-to-end tests run ``vrkit run`` in subprocesses, as a user would (DDP re-runs command lines,
Ray starts worker processes), on the smoke recipe shrunk to seconds, and compare with one run of
the local executor in one process.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vrkit.runner.parallel import start_workers, worker_gpus
from vrkit.training.distributed import per_rank_batch, processes

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "recipes" / "smoke.yaml"
SHRINK = ["data.options.frames_per_scene=3", "train.max_steps=3", "train.batch_size=2", "trainer.accelerator=cpu",
          "trainer.enable_progress_bar=false"]
DDP = ["trainer.devices=2", "trainer.strategy=ddp"]


def vrkit_run(out: Path, *sets: str, cwd: Path | None = None, extra: tuple[str, ...] = (), launcher: tuple[str, ...] = (),
              env: dict | None = None, timeout: int = 600, wait: bool = True):
    args = [a for s in (*SHRINK, *sets) for a in ("--set", s)]
    command = [*launcher, *((sys.executable,) if not launcher else ()), "-m", "vrkit.cli.main", "run", str(SMOKE),
               "--out", str(out), *args, *extra]
    full_env = {**os.environ, **(env or {})}
    if not wait:
        return subprocess.Popen(command, cwd=cwd, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, start_new_session=True)
    return subprocess.run(command, cwd=cwd, env=full_env, capture_output=True, text=True, timeout=timeout)


def records(out: Path) -> dict[str, dict]:
    """Stage id -> its done.json, for every finished stage of a run folder."""
    return {r["id"]: r for r in (json.loads(p.read_text()) for p in (out / "stages").glob("*/*/done.json"))}


def file_hashes(out: Path) -> dict[tuple[str, str], str]:
    return {(sid, name): info["sha256"] for sid, r in records(out).items() for name, info in r["files"].items()}


def ious(out: Path) -> dict[tuple[str, str], float]:
    rows = json.loads((out / "results.json").read_text())["results"]
    return {(r["method"], r["rig"]): r["iou"] for r in rows if r.get("row", "seed") == "seed"}


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """The shrunk smoke recipe run by the local executor in one process: what the others must match."""
    out = tmp_path_factory.mktemp("local") / "run"
    done = vrkit_run(out)
    assert done.returncode == 0, done.stderr[-2000:]
    return out


# -- the global batch ------------------------------------------------------------------------


def test_processes_count_devices_times_nodes():
    assert processes({"accelerator": "cpu", "devices": 2, "strategy": "ddp"}) == 2
    assert processes({"accelerator": "gpu", "devices": [0, 3], "num_nodes": 4}) == 8
    assert processes({"accelerator": "cpu", "devices": "0,1,2"}) == 3
    assert processes({"accelerator": "cpu"}) == 1  # Lightning's CPU "auto" is one process
    assert processes({"accelerator": "cpu", "devices": 4, "strategy": "single_device"}) == 1
    assert per_rank_batch(12, {"accelerator": "cpu", "devices": 3}) == 4


def test_a_batch_the_processes_do_not_divide_is_refused_in_one_line(tmp_path):
    done = vrkit_run(tmp_path / "run", "trainer.devices=3", "trainer.strategy=ddp", extra=("--plan",))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "train.batch_size" in lines[0] and "3 training processes" in lines[0], done.stderr
    assert not (tmp_path / "run").exists()


# -- who leads --------------------------------------------------------------------------------

_LAUNCH_VARS = ("RANK", "LOCAL_RANK", "NODE_RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT", "TORCHELASTIC_RUN_ID",
                "TORCHELASTIC_USE_AGENT_STORE", "GROUP_RANK", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_JOB_NAME",
                "SLURM_NODELIST", "SLURM_JOB_ID", "SLURM_LOCALID", "SLURM_NODEID", "SLURM_NTASKS_PER_NODE")


@pytest.mark.parametrize("env, trainer, rank, size, agent", [
    ({}, {"accelerator": "cpu", "devices": 2}, 0, 1, False),  # by hand, one node: vrkit starts the ranks itself
    ({"TORCHELASTIC_RUN_ID": "x", "RANK": "3", "WORLD_SIZE": "8", "MASTER_ADDR": "head", "MASTER_PORT": "29400",
      "TORCHELASTIC_USE_AGENT_STORE": "True"}, {}, 3, 8, True),
    ({"SLURM_NTASKS": "4", "SLURM_NTASKS_PER_NODE": "2", "SLURM_PROCID": "2", "SLURM_JOB_NAME": "train",
      "SLURM_NODELIST": "node[1-2]", "SLURM_JOB_ID": "1234"}, {}, 2, 4, False),
    ({"NODE_RANK": "1", "MASTER_ADDR": "head"}, {"devices": 4, "num_nodes": 2}, 1, 2, False),  # Lightning's per-node launch
    ({}, {"devices": 4, "num_nodes": 2}, 0, 2, False),  # ... whose node 0 leads
])
def test_current_launch_reads_the_launchers_variables(monkeypatch, env, trainer, rank, size, agent):
    from vrkit.runner.ddp import current_launch

    for name in _LAUNCH_VARS:  # set first, so that undo restores them even where Lightning writes os.environ itself
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    launch = current_launch(trainer)  # SLURMEnvironment writes MASTER_ADDR and MASTER_PORT into os.environ
    assert (launch.rank, launch.size, launch.agent_store) == (rank, size, agent)
    assert launch.external == bool(env or trainer.get("num_nodes", 1) > 1)


def test_sync_batchnorm_on_cpu_is_refused_before_anything_runs(tmp_path):
    done = vrkit_run(tmp_path / "run", *DDP, "trainer.sync_batchnorm=true", extra=("--plan",))
    assert done.returncode == 2 and "trainer.sync_batchnorm" in done.stderr and "GPUs only" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


# -- Lightning DDP inside a stage ------------------------------------------------------------


@pytest.mark.slow
def test_ddp_smoke_run_two_cpu_processes_only_rank_zero_writes(tmp_path, one_process):
    cwd, scratch = tmp_path / "cwd", tmp_path / "scratch"
    cwd.mkdir(), scratch.mkdir()
    out = cwd / "run"
    # A MASTER_ADDR a shell left behind: Lightning starts both ranks here, so it must not be used.
    done = vrkit_run(out, *DDP, cwd=cwd, env={"TMPDIR": str(scratch), "MASTER_ADDR": "node1"}, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "being computed by another run" not in done.stderr  # the old deadlock's line
    trained = {sid: r["summary"] for sid, r in records(out).items() if r["kind"] == "train"}
    assert len(trained) == 3
    for summary in trained.values():  # two processes, each with half of the global batch of 2
        assert summary["processes"] == 2 and summary["batch_per_process"] == 1 and summary["steps"] == 3
    # Rank 1 wrote nothing that stayed: no folder beside the run, no scratch left, no half stage.
    assert sorted(p.name for p in cwd.iterdir()) == ["run"]
    assert list(scratch.iterdir()) == []
    assert not list((out / "stages").glob("*/.tmp-*"))
    # The same plan and outputs as one process; the models differ only as their samples do.
    assert set(records(out)) == set(records(one_process))
    assert {k for k in file_hashes(out)} == {k for k in file_hashes(one_process)}
    single = {sid: r["summary"] for sid, r in records(one_process).items() if r["kind"] == "train"}
    for sid, summary in trained.items():
        assert summary["final_loss"] == pytest.approx(single[sid]["final_loss"], rel=0.2)
    assert ious(out).keys() == ious(one_process).keys()
    for cell, iou in ious(out).items():
        assert abs(iou - ious(one_process)[cell]) < 0.1


@pytest.mark.slow
def test_torchrun_ranks_follow_rank_zero(tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    if not torchrun.exists():
        pytest.skip("no torchrun beside this Python")
    out = tmp_path / "run"
    done = vrkit_run(out, *DDP, launcher=(str(torchrun), "--standalone", "--nproc_per_node=2"), cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert done.stderr.count("finished 17 stage(s)") == 1  # rank 1 planned and reported nothing
    trained = [r["summary"] for r in records(out).values() if r["kind"] == "train"]
    assert len(trained) == 3 and all(s["processes"] == 2 for s in trained)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


# -- one machine, many GPUs ------------------------------------------------------------------


def test_worker_gpus_share_the_devices():
    assert worker_gpus(2, ["0", "1"]) == [["0"], ["1"]]
    assert worker_gpus(2, ["4", "5", "6", "7", "8"]) == [["4", "5"], ["6", "7"]]
    assert worker_gpus(3, ["0"]) == [["0"], ["0"], ["0"]]
    assert worker_gpus(2, []) == [[], []]


def _visible_devices(delay: float) -> tuple[int, str]:
    time.sleep(delay)
    return os.getpid(), os.environ.get("CUDA_VISIBLE_DEVICES", "")


def test_parallel_workers_each_see_their_own_gpus(monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3,5")  # a faked device list: nothing here initialises CUDA
    pool = start_workers(2, "spawn")
    try:
        seen: dict[int, str] = {}
        while len(seen) < 2:  # until both workers answered (each task holds its worker a moment)
            for pid, devices in [f.result(timeout=120) for f in [pool.submit(_visible_devices, 0.5) for _ in range(2)]]:
                seen[pid] = devices
    finally:
        pool.shutdown()
    assert sorted(seen.values()) == ["3", "5"]


# -- the Ray executor ------------------------------------------------------------------------

ray = pytest.importorskip("ray")


@pytest.mark.slow
def test_ray_executor_results_equal_the_local_executors(tmp_path, one_process):
    out = tmp_path / "run"
    done = vrkit_run(out, extra=("--executor", "ray"), env={"RAY_ADDRESS": ""})
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert file_hashes(out) == file_hashes(one_process)  # same keys, seeds and bytes
    assert ious(out) == ious(one_process)
    # The progress lines of the local executor: every stage started and finished once, with an estimate.
    assert done.stderr.count("[17/17] report") == 1 and "finished 17 stage(s), reused 0" in done.stderr
    assert not (out / "stages" / ".checks").exists()


def _busy_stage_pid(stages: Path, kind: str) -> int | None:
    """The pid of a process writing a ``kind`` stage now (its ``.tmp-<name>-<pid>-<n>`` folder)."""
    for tmp in (stages / kind).glob(".tmp-*"):
        pid = tmp.name.rsplit("-", 2)[-2]
        if pid.isdigit():
            return int(pid)
    return None


@pytest.mark.slow
def test_ray_retries_a_stage_whose_worker_is_killed_and_a_killed_driver_resumes(tmp_path, one_process):
    # More steps than the reference run, so that a training lasts long enough to be killed in.
    steps = "train.max_steps=25"
    out = tmp_path / "run"
    driver = vrkit_run(out, steps, extra=("--executor", "ray"), env={"RAY_ADDRESS": ""}, wait=False)
    try:
        deadline, victim = time.monotonic() + 300, None
        while victim is None and driver.poll() is None and time.monotonic() < deadline:
            victim = _busy_stage_pid(out / "stages", "train")
            time.sleep(0.05)
        assert victim is not None and victim != driver.pid, "no Ray worker was seen training"
        os.kill(victim, signal.SIGKILL)
        log, _ = driver.communicate(timeout=600)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    assert driver.returncode == 0, log[-3000:]
    killed = records(out)
    assert len(killed) == 16 and all((out / "stages").glob("*/*/done.json"))

    # The driver killed in the middle of a run: the rerun goes on from what the store holds.
    again = tmp_path / "again"
    driver = vrkit_run(again, steps, extra=("--executor", "ray"), env={"RAY_ADDRESS": ""}, wait=False)
    try:
        deadline = time.monotonic() + 300
        while len(records(again)) < 8 and driver.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        os.killpg(driver.pid, signal.SIGKILL)  # the driver and everything it started
        driver.wait()
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    finished = len(records(again))  # a stage may still commit as the driver dies: at least these
    assert 8 <= finished < 16
    done = vrkit_run(again, steps, extra=("--executor", "ray"), env={"RAY_ADDRESS": ""})
    assert done.returncode == 0, done.stderr[-3000:]
    reused = int(re.search(r"(\d+) of 17 stages already done", done.stderr).group(1))
    assert finished <= reused < 16 and f"finished {17 - reused} stage(s), reused {reused}" in done.stderr
    # Retried and resumed runs hold exactly the uninterrupted run's outputs.
    assert file_hashes(again) == file_hashes(out)


def _elsewhere(folder: str, name: str, token: str):
    """A node that sees another file system: it writes its token where the driver does not look."""
    from pathlib import Path as P

    other = P(folder).parent.parent / "elsewhere"
    other.mkdir(exist_ok=True)
    (other / name).write_text(token)
    return "node-b", str(other / name)


@pytest.mark.slow
def test_a_worker_that_sees_another_store_refuses_the_run(tmp_path):
    from vrkit.errors import ConfigError
    from vrkit.runner.executors import RayExecutor

    executor = RayExecutor()
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test file
    ray.init(_node_ip_address="127.0.0.1", num_cpus=1, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        stages = tmp_path / "run" / "stages"
        stages.mkdir(parents=True)
        executor.check_store(stages)  # one node, which sees this folder
        with pytest.raises(ConfigError, match=r"see another stage store than this process: .*shared storage"):
            executor.check_store(stages, write=_elsewhere)
        assert not (stages / ".checks").exists()
    finally:
        ray.shutdown()
