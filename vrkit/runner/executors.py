"""Where a run's stages are computed: one interface, the local executor and the Ray executor behind it.

:func:`vrkit.runner.execute` decides what to compute (the plan less what the store holds) and
writes the report; an executor decides where each stage runs. Both executors compute a stage the
same way, through :meth:`~vrkit.store.StageStore.run` (its lock, its atomic commit) and
:func:`vrkit.runner._compute`, so a stage's key, seed, inputs and outputs do not depend on which one
ran it, and neither the plan nor the store knows.

- ``local`` (the default): stage after stage in this process, or ``--parallel N`` stages at once
  in worker processes of this machine (:mod:`vrkit.runner.parallel`).
- ``ray``: every stage a Ray task, started as soon as its inputs are finished and placed by Ray
  on a node with the CPUs (and, for trainings on GPUs, the GPUs) it declares. It joins the
  cluster at ``RAY_ADDRESS`` (Ray's convention), or starts a local Ray for the run. The stage
  store must be a folder every node sees: :meth:`RayExecutor.check_store` has a task on each node
  write a token that this process then reads, and refuses the run when one cannot be read.
"""

from __future__ import annotations

import os
import socket
import time
import uuid
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from vrkit.errors import ConfigError, VrkitError
from vrkit.recipes import Recipe, Stage

__all__ = ["Executor", "LocalExecutor", "RayExecutor", "RunState", "EXECUTORS", "make_executor"]


@dataclass
class RunState:
    """What the stages of one run share, whichever executor computes them."""

    recipe: Recipe
    store: Any  # StageStore
    out: Path
    folders: dict[str, Path]
    progress: Any  # Progress
    adapters: dict[str, Any]
    quiet: bool
    ran: list[str]
    reused: list[str]


class Executor:
    """Computes stages of a plan, each once its dependencies are in ``run.folders``."""

    name = "?"
    #: Whether the run renders the prepare stages' frames ahead, in processes of this machine.
    renders_ahead = True
    #: Stages at once: what the progress lines' estimate divides by.
    slots = 1

    def compute(self, stages: Sequence[Stage], run: RunState) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Release what the executor started (worker processes, a local Ray)."""


def schedule(stages: Sequence[Stage], run: RunState, submit: Callable[[Stage, dict[str, Path]], Future],
             slots: int) -> None:
    """Run ``stages`` through ``submit`` (a Future of ``(folder, computed)`` per stage), ``slots`` at
    a time, with the same progress lines for every executor that computes stages elsewhere."""
    from vrkit.runner import _count
    from vrkit.runner.parallel import run_ready_stages

    started: dict[str, float] = {}

    def begin(stage: Stage) -> None:
        started[stage.id] = time.perf_counter()
        run.progress.start(stage.id, stage.kind)

    def end(stage: Stage, folder: Path, computed: bool) -> None:
        _count(stage, computed, time.perf_counter() - started[stage.id], run.progress, run.ran, run.reused, named=True)

    def failed(stage: Stage, err: BaseException, running: Sequence[Stage]) -> None:
        # The error line itself comes once they are done, which may take a while.
        if running and not _lost_worker(err):
            run.progress._print(f"vrkit: stage {stage.id} failed; waiting for the {len(running)} stage(s) running "
                                f"beside it to finish ({', '.join(s.id for s in running)}), then stopping")

    run_ready_stages(stages, run.folders, submit, slots, on_start=begin, on_finish=end, on_failure=failed)


def _lost_worker(err: BaseException) -> bool:
    from concurrent.futures.process import BrokenProcessPool

    return isinstance(err, BrokenProcessPool)


class LocalExecutor(Executor):
    """This process, or ``parallel`` worker processes of this machine."""

    name = "local"

    def __init__(self, parallel: int = 1):
        self.parallel = self.slots = max(1, int(parallel))

    def compute(self, stages: Sequence[Stage], run: RunState) -> None:
        if self.parallel > 1 and len(stages) > 1:
            self._in_workers(stages, run)
            return
        import functools

        from vrkit.runner import _compute, _count

        for stage in stages:
            run.progress.start(stage.id, stage.kind)
            start = time.perf_counter()
            run.folders[stage.id], computed = run.store.run(
                stage.kind, stage.id, stage.key,
                functools.partial(_compute, run.recipe, stage, run.folders, run.progress, run.adapters, run.out))
            _count(stage, computed, time.perf_counter() - start, run.progress, run.ran, run.reused)

    def _in_workers(self, stages: Sequence[Stage], run: RunState) -> None:
        from concurrent.futures.process import BrokenProcessPool

        from vrkit import runner
        from vrkit.runner.parallel import compute_in_worker, start_workers, stop_workers

        pool = start_workers(self.parallel, runner.PARALLEL_CONTEXT)
        try:
            schedule(stages, run, lambda stage, deps: pool.submit(compute_in_worker, run.recipe, stage, deps,
                                                                  run.store.root, run.out, run.quiet),
                     self.parallel)
        except KeyboardInterrupt:
            stop_workers(pool)  # what they were writing is left in .tmp folders, which the next run removes
            raise
        except BrokenProcessPool:  # a worker was killed (the out-of-memory killer, a signal): no traceback to show
            # The pool then fails every running stage at once, so which one's worker died is unknown.
            running = sorted(set(s.id for s in stages) - set(run.ran) - set(run.reused) - set(run.folders))
            raise VrkitError(f"a --parallel worker process died (killed by a signal, or out of memory?) while "
                             f"computing one of {', '.join(running[:4])}{' ...' if len(running) > 4 else ''}; the "
                             "stages finished before are kept, and a rerun resumes after them") from None
        finally:
            pool.shutdown(wait=False, cancel_futures=True)


# -- Ray -------------------------------------------------------------------------------------

#: Where the store check's tokens go, inside the stage folder (removed after the check).
CHECKS = ".checks"
#: Ray retries a stage whose worker process died (the store's lock and atomic commit make that safe).
RAY_RETRIES = 3


def _ray():
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'vrkit[ray]'") from None
    return ray


def _compute_as_ray_task(recipe: Recipe, stage: Stage, deps: dict[str, Path], stages_root: Path, out: Path,
                         quiet: bool, threads: int) -> tuple[Path, bool]:
    """A stage, computed by a Ray worker exactly as a ``--parallel`` worker computes it."""
    import torch

    from vrkit.runner.parallel import NO_BAR_ENV, compute_in_worker

    torch.set_num_threads(max(1, threads))  # the CPUs the task declared, as the local executor gives a stage
    os.environ[NO_BAR_ENV] = "1"
    return compute_in_worker(recipe, stage, deps, stages_root, out, quiet)


def _write_token(folder: str, name: str, token: str) -> tuple[str, str]:
    """On one node: write ``token`` into the store's check folder; (host, path written)."""
    path = Path(folder) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(token)
    return socket.gethostname(), str(path)


class RayExecutor(Executor):
    """Every stage a Ray task with the resources it declares; the cluster at ``RAY_ADDRESS`` or a local one."""

    name = "ray"
    renders_ahead = False  # the prepare stages render on the nodes, in parallel across the cluster

    def __init__(self, parallel: int | None = None):
        _ray()  # refused before the run writes anything, when Ray is not installed
        self.parallel = parallel
        self.slots = 1
        self._started_here = False

    # -- the cluster

    def connect(self) -> dict[str, float]:
        """Join ``RAY_ADDRESS``'s cluster, or start a local Ray with this machine's CPUs; its resources."""
        ray = _ray()
        from vrkit.runner.parallel import usable_cpus

        if not ray.is_initialized():
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if not os.environ.get("RAY_ADDRESS"):  # a Ray of this machine only, on its loopback address
                options.update(num_cpus=usable_cpus(), _node_ip_address="127.0.0.1")
                self._started_here = True
            try:
                ray.init(**options)
            except ConnectionError as err:
                raise ConfigError(f"RAY_ADDRESS={os.environ.get('RAY_ADDRESS')!r}: no Ray cluster answers there "
                                  f"({' '.join(str(err).split())[:200]})") from None
        return dict(ray.cluster_resources())

    def close(self) -> None:
        ray = _ray()
        if self._started_here and ray.is_initialized():
            ray.shutdown()

    def check_store(self, stages_root: Path, write: Callable[[str, str, str], tuple[str, str]] = _write_token) -> None:
        """Refuse the run unless every node's workers write into the store this process reads
        (``write`` runs on each node: it writes a token and says where)."""
        ray = _ray()
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        token = uuid.uuid4().hex
        folder = stages_root.resolve() / CHECKS
        write = ray.remote(num_cpus=0, max_retries=0)(write)
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        refs = [write.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote(
            str(folder), f"{token}-{i}", token) for i, n in enumerate(nodes)]
        try:
            for i, (node, (host, path)) in enumerate(zip(nodes, ray.get(refs))):
                seen = folder / f"{token}-{i}"
                if not seen.is_file() or seen.read_text() != token:
                    raise ConfigError(f"the Ray workers on node {host} ({node.get('NodeManagerAddress')}) see another "
                                      f"stage store than this process: {stages_root.resolve()} must be a folder every "
                                      "node sees (shared storage; set outputs.stages or --out to such a path)")
        finally:
            import shutil

            shutil.rmtree(folder, ignore_errors=True)

    # -- resources

    def _per_stage_cpus(self, resources: dict[str, float]) -> int:
        """CPUs each stage declares: the cluster's CPUs shared by the stages that run at once
        (``--parallel``, else one stage per node), at most a node's worth."""
        ray = _ray()
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        node_cpus = max([int(n.get("Resources", {}).get("CPU", 0)) for n in nodes] or [1])
        at_once = self.parallel or max(1, len(nodes))
        return max(1, min(node_cpus, int(resources.get("CPU", 1)) // at_once))

    def resources(self, recipe: Recipe, stage: Stage, cpus: int, cluster: dict[str, float]) -> dict[str, float]:
        """What ``stage`` asks Ray for: ``cpus`` threads, and the GPUs its training or evaluation uses."""
        from vrkit.runner.ddp import stage_processes

        accelerator = str((recipe.fit_trainer if stage.kind == "fit" else recipe.trainer).get("accelerator", "auto")).lower()
        gpus_wanted = accelerator in ("gpu", "cuda") or (accelerator == "auto" and cluster.get("GPU", 0) > 0)
        if stage.kind in ("train", "fit"):
            n = stage_processes(recipe, stage)
            if gpus_wanted:
                # A GPU node has fewer CPUs per GPU than a stage would take: ask for a GPU's share.
                share = max(1, int(cluster.get("CPU", 1) // max(1.0, cluster.get("GPU", 1))))
                return {"num_cpus": min(cpus, share * n), "num_gpus": n}
            return {"num_cpus": max(cpus, n), "num_gpus": 0}
        if stage.kind == "evaluate" and gpus_wanted:
            return {"num_cpus": min(cpus, max(1, int(cluster.get("CPU", 1) // max(1.0, cluster.get("GPU", 1))))), "num_gpus": 1}
        return {"num_cpus": cpus, "num_gpus": 0}

    # -- computing

    def compute(self, stages: Sequence[Stage], run: RunState) -> None:
        ray = _ray()
        if not stages:  # all reused: no cluster to join
            return
        if int(run.recipe.trainer.get("num_nodes", 1) or 1) > 1:
            raise ConfigError("trainer.num_nodes > 1 with --executor ray: Ray places each training on one node; "
                              "use trainer.devices for the GPUs of a node, or launch the run with torchrun/srun",
                              key="trainer.num_nodes")
        cluster = self.connect()
        self.check_store(run.store.root)
        cpus = self._per_stage_cpus(cluster)
        task = ray.remote(max_retries=RAY_RETRIES)(_compute_as_ray_task)
        stages_root, out = run.store.root.resolve(), run.out.resolve()
        # Stages at once: as many as the cluster's CPUs hold at the declared size (Ray queues the rest).
        self.slots = run.progress.parallel = max(1, int(cluster.get("CPU", 1)) // cpus)
        refs: dict[str, Any] = {}

        def submit(stage: Stage, deps: dict[str, Path]) -> Future:
            options = self.resources(run.recipe, stage, cpus, cluster)
            ref = task.options(**options).remote(run.recipe, stage, {k: Path(v).resolve() for k, v in deps.items()},
                                                 stages_root, out, run.quiet, int(options["num_cpus"]))
            refs[stage.id] = ref
            return ref.future()

        try:
            schedule(stages, run, submit, self.slots)
        except KeyboardInterrupt:
            for ref in refs.values():
                ray.cancel(ref, force=True)
            raise
        except ray.exceptions.RayTaskError as err:  # the stage's own exception (one line), not Ray's wrapping of it
            raise (err.cause if isinstance(err.cause, BaseException) else VrkitError(str(err).splitlines()[-1])) from None
        except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as err:
            raise VrkitError(f"a Ray worker died {RAY_RETRIES + 1} times computing a stage ({type(err).__name__}); the "
                             "stages finished before are kept, and a rerun resumes after them") from None


EXECUTORS: dict[str, Callable[..., Executor]] = {"local": LocalExecutor, "ray": RayExecutor}


def make_executor(name: str, parallel: int | None = None) -> Executor:
    """The executor called ``name`` (``--executor``); ``parallel`` is ``--parallel``."""
    if name not in EXECUTORS:
        raise ConfigError(f"--executor {name!r}: expected one of {', '.join(EXECUTORS)}")
    if name == "local":
        return LocalExecutor(parallel or 1)
    return EXECUTORS[name](parallel)
