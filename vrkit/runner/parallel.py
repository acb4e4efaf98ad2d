"""``vrkit run --parallel N``: up to N stages at once, each in a worker process, as their inputs finish.

Small BEV models use many CPU threads poorly: two one-thread trainings side by side finish about
1.25x sooner on two cores than one two-thread training after another, and more so on machines
with more cores. So independent stages (the trainings of different experiments, the evaluations
of different targets) may run at the same time. A stage starts only once every stage it depends on
is finished, in plan order among those that are ready, except that a ready evaluation goes first:
it takes seconds, and then a run stopped half-way has the results of every model it trained. Each
worker gets an equal share of the CPU threads unless ``OMP_NUM_THREADS`` says otherwise.

Results do not depend on this: a stage's key, seed and inputs are the same however it is
scheduled. (Float sums over a different number of threads may round differently, as they do on
another machine.) Workers compute through the same :class:`~vrkit.store.StageStore` and
its locks, so they also share work with other runs of the recipe. When a stage fails, no further
stage starts; the ones running finish and are kept (a rerun resumes after them), and then the
first failure is raised. A worker dies with the run: killing the run kills its stages too.

Workers are spawned, not forked (a fork would inherit the parent's OpenMP and Embree threads,
which do not survive it), so plugins must be importable in a fresh process, as every
entry-point plugin is.
"""

from __future__ import annotations

import os
import pickle
import sys
from concurrent.futures import FIRST_COMPLETED, Future, wait
from pathlib import Path
from typing import Any, Callable, Sequence

from vrkit.errors import VrkitError
from vrkit.recipes import Recipe, Stage

__all__ = ["run_ready_stages", "start_workers", "stop_workers", "thread_share", "compute_in_worker", "visible_gpus",
           "worker_gpus"]

#: ``submit(stage, dep_folders) -> Future`` of ``(folder, computed)``.
Submit = Callable[[Stage, dict[str, Path]], Future]


def run_ready_stages(stages: Sequence[Stage], folders: dict[str, Path], submit: Submit, parallel: int,
                     on_start: Callable[[Stage], None] = lambda s: None,
                     on_finish: Callable[[Stage, Path, bool], None] = lambda s, f, c: None,
                     on_failure: Callable[[Stage, BaseException, list[Stage]], None] = lambda s, e, r: None) -> None:
    """Run ``stages`` through ``submit``, at most ``parallel`` at a time, each once its dependencies are in ``folders``.

    ``folders`` holds the finished dependencies from before the run and receives each stage's
    folder as it finishes. A stage whose dependency is neither in ``folders`` nor among ``stages``
    is a caller's error (the executor checks ``--only`` selections before this). The callbacks
    hear of each stage as it starts, finishes, or fails (with the stages still running).

    Raises:
        the first exception a stage raised, once every stage already running has finished.
    """
    pending = list(stages)
    known = set(folders) | {s.id for s in pending}
    missing = sorted({d for s in pending for d in s.deps if d not in known})
    if missing:
        raise ValueError(f"stages depend on {missing}, which are neither finished nor to run")
    running: dict[Future, Stage] = {}
    failure: BaseException | None = None
    while pending or running:
        if failure is None:
            ready = [s for s in pending if all(d in folders for d in s.deps)]
            for stage in sorted(ready, key=lambda s: s.kind != "evaluate"):  # stable: plan order otherwise
                if len(running) >= parallel:
                    break
                pending.remove(stage)
                on_start(stage)
                running[submit(stage, {d: folders[d] for d in stage.deps})] = stage
        if not running:  # after a failure, the stages that waited for the failed one never start
            break
        finished, _ = wait(running, return_when=FIRST_COMPLETED)
        for future in finished:
            stage = running.pop(future)
            try:
                folder, computed = future.result()
            except BaseException as err:  # noqa: BLE001 - kept for after the running stages finish
                on_failure(stage, err, list(running.values()))
                failure = failure or err
                continue
            folders[stage.id] = folder
            on_finish(stage, folder, computed)
    if failure is not None:
        raise failure


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the system has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def thread_share(parallel: int, cpus: int | None = None) -> int:
    """CPU threads for each of ``parallel`` workers: an equal share of this process's CPUs, at least one."""
    return max(1, (usable_cpus() if cpus is None else cpus) // max(1, parallel))


def visible_gpus() -> list[str]:
    """The GPUs this process may use: ``CUDA_VISIBLE_DEVICES`` where set, else every CUDA device."""
    listed = os.environ.get("CUDA_VISIBLE_DEVICES")
    if listed is not None:
        return [d.strip() for d in listed.split(",") if d.strip() and d.strip() != "-1"]
    try:
        import torch

        return [str(i) for i in range(torch.cuda.device_count())]
    except Exception:  # noqa: BLE001 - no CUDA build, no driver: no GPUs
        return []


def worker_gpus(parallel: int, gpus: Sequence[str]) -> list[list[str]]:
    """The GPUs each of ``parallel`` workers gets: an equal contiguous share when there are at least
    as many GPUs as workers, else one GPU each, shared round-robin (several small trainings to a GPU).

    >>> worker_gpus(2, ["0", "1", "2", "3"])
    [['0', '1'], ['2', '3']]
    >>> worker_gpus(3, ["0", "1"])
    [['0'], ['1'], ['0']]
    """
    if not gpus:
        return [[] for _ in range(parallel)]
    if len(gpus) < parallel:
        return [[gpus[i % len(gpus)]] for i in range(parallel)]
    share = len(gpus) // parallel
    return [list(gpus[i * share:(i + 1) * share]) for i in range(parallel)]


def start_workers(parallel: int, context: str = "spawn"):
    """A process pool of ``parallel`` workers for :func:`compute_in_worker`; on a machine with GPUs
    each worker sees only its own (``CUDA_VISIBLE_DEVICES``), so N trainings on N GPUs run at once."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    ctx = multiprocessing.get_context(context)
    threads = None if os.environ.get("OMP_NUM_THREADS") else thread_share(parallel)
    shares = worker_gpus(parallel, visible_gpus())
    devices = None
    if any(shares):
        devices = ctx.Queue()  # each worker takes one share as it starts (the pool never replaces a worker)
        for share in shares:
            devices.put(",".join(share))
    return ProcessPoolExecutor(max_workers=parallel, mp_context=ctx, initializer=_init_worker, initargs=(threads, devices))


def stop_workers(pool) -> None:
    """End ``pool``'s workers now, in the middle of their stages (an interrupted run). SIGKILL, as
    :func:`_die_with_parent`: a worker inside a Lightning fit catches SIGTERM and would go on."""
    processes = getattr(pool, "_processes", None) or {}  # the pool keeps no public handle on them
    for process in list(processes.values()):
        process.kill()


def _init_worker(threads: int | None, devices=None) -> None:
    _die_with_parent()
    if devices is not None:  # before anything initialises CUDA in this process
        os.environ["CUDA_VISIBLE_DEVICES"] = devices.get()
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    # Two Lightning bars drawn into one terminal at once are unreadable: the run's own lines say
    # which stage is where.
    os.environ[NO_BAR_ENV] = "1"


#: Set in workers: no Lightning progress bar (see :func:`vrkit.runner.stages._interactive`).
NO_BAR_ENV = "VRKIT_NO_PROGRESS_BAR"


def _die_with_parent() -> None:
    """Ask Linux to end this worker when the run that started it dies (a killed run's stages
    must not go on computing unseen); elsewhere the pool's own shutdown has to do. SIGKILL, not
    SIGTERM: Lightning's trainer catches SIGTERM, and a worker that caught it lived on, orphaned.
    What the worker was writing stays in a ``.tmp`` folder, which the next run removes."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        import signal

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


#: Per worker process: the data adapters its stages share (building one may index a data set).
_ADAPTERS: dict[str, Any] = {}


def compute_in_worker(recipe: Recipe, stage: Stage, deps: dict[str, Path], stages_root: Path, out: Path,
                      quiet: bool) -> tuple[Path, bool]:
    """Compute ``stage`` in a worker, through the stage store at ``stages_root``; its (folder, computed)."""
    import functools

    from vrkit.runner import _compute
    from vrkit.runner.progress import Progress
    from vrkit.store import StageStore

    progress = Progress([stage.kind], quiet=quiet)
    progress.task(stage.id)  # in-stage updates name the stage: several are running
    store = StageStore(stages_root)
    try:
        return store.run(stage.kind, stage.id, stage.key,
                         functools.partial(_compute, recipe, stage, dict(deps), progress, _ADAPTERS, out))
    except Exception as err:  # noqa: BLE001 - it must cross back to the run, as the line it is
        raise _picklable(err) from None


def _picklable(err: Exception) -> Exception:
    """``err`` if it survives pickling back to the run, else a :class:`VrkitError` with its line."""
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:  # noqa: BLE001 - any failure to round-trip
        return VrkitError(str(err) if isinstance(err, VrkitError) else f"{type(err).__name__}: {err}")
