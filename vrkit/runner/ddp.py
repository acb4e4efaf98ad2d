"""A training stage in several processes (Lightning DDP), with rank 0 the only process that writes.

Lightning's ``ddp`` strategy makes its extra processes by running the script's command line
again. Were that ``vrkit run``, every rank would plan the recipe and wait on the stage lock rank
0 holds while rank 0 waits for them to join: a deadlock. So a stage that trains in more than one
process (``trainer.devices`` x ``trainer.num_nodes`` > 1, for BEV trainings and synthesizer fits
alike) runs as a short script of its own, ``python -m vrkit.runner.ddp_job JOB``: the stage's process
writes JOB (the recipe, the stage, the folders of its inputs), starts that script and waits. Lightning
re-runs that command line for ranks 1..N-1, so planning, locks, the store and the report stay in
one process, whichever executor computes the stage (this process, a ``--parallel`` worker, a Ray
task). Every rank runs the stage function on a private scratch folder; rank 0 moves its outputs
into the stage's temporary folder, which the store commits as for any stage.

When a launcher outside vrkit made the processes (``torchrun``, SLURM's ``srun``, or
``NODE_RANK``/``LOCAL_RANK`` set by hand on each node, as Lightning's multi-node docs describe),
every process runs ``vrkit run``. Global rank 0 leads: it plans, locks, computes and writes. The
others follow (:func:`follow`): they take each training job that rank 0 publishes on a TCP
key-value store at the launcher's ``MASTER_ADDR:MASTER_PORT`` (torch's ``TCPStore``; under torchrun,
its agent's store) and run the same job script with their own ranks, until rank 0 says stop. A
follower reads the stage inputs from the paths rank 0 gives, so on several nodes the stage store
must be on storage every node sees, as it must for the Ray executor.
"""

from __future__ import annotations

import os
import pickle
import shutil
import socket
import subprocess
import sys
import tempfile
import traceback
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Mapping

from vrkit.errors import ConfigError, VrkitError
from vrkit.recipes import Recipe, Stage
from vrkit.training.distributed import processes

__all__ = ["stage_processes", "compute_in_processes", "Launch", "current_launch", "follow", "Leader", "main"]

#: The job script (``python -m``); Lightning re-runs its command line for the other local ranks.
JOB_MODULE = "vrkit.runner.ddp_job"
JOB_FILE = "job.pkl"
RESULT_FILE = "result.pkl"
#: Store keys: the n-th job (or STOP), and each follower's acknowledgement of the stop.
_JOB_KEY = "vrkit/job/{}"
_ACK_KEY = "vrkit/ack/{}"
STOP = b"stop"
#: How long a follower waits for rank 0's next job at most (rank 0 may render and evaluate for long).
FOLLOWER_WAIT = timedelta(days=30)
#: How long rank 0 waits, at the end of a run, for the followers to read its stop.
STOP_WAIT_S = 60.0
#: Variables of torchrun's agent that make torch join the agent's store; a job must host its own.
_AGENT_STORE_ENV = "TORCHELASTIC_USE_AGENT_STORE"


def stage_processes(recipe: Recipe, stage: Stage) -> int:
    """How many processes ``stage`` trains in: the trainer block's devices x nodes for a training
    (a checkpoint evaluated as it is trains nothing) or a synthesizer fit; 1 for any other stage."""
    if stage.kind == "train":
        from vrkit.runner.stages import train_spec

        return processes(recipe.trainer) if train_spec(recipe, stage).max_steps > 0 else 1
    if stage.kind == "fit":
        return processes(recipe.fit_trainer)
    return 1


# -- who this process is ---------------------------------------------------------------------


@dataclass(frozen=True)
class Launch:
    """How ``vrkit run`` was started: by a launcher of several processes (``external``) or by hand."""

    rank: int = 0
    external: bool = False
    #: ``vrkit run`` processes the launcher started (ranks 1.. follow rank 0).
    size: int = 1
    address: str = "127.0.0.1"
    port: int = 0
    #: torchrun's agent hosts a store at MASTER_ADDR:MASTER_PORT that every rank joins as a client.
    agent_store: bool = False


def current_launch(trainer: Mapping[str, Any] | None = None) -> Launch:
    """This process's place among the ``vrkit run`` processes a launcher started, from the
    variables Lightning's own cluster environments read (torchrun, SLURM, or set by hand)."""
    from lightning.fabric.plugins.environments import SLURMEnvironment, TorchElasticEnvironment

    env = os.environ
    if TorchElasticEnvironment.detect():
        return Launch(int(env.get("RANK", 0)), True, int(env.get("WORLD_SIZE", 1)), env.get("MASTER_ADDR", "127.0.0.1"),
                      int(env.get("MASTER_PORT", 29500)), env.get(_AGENT_STORE_ENV) == str(True))
    if SLURMEnvironment.detect() and int(env.get("SLURM_NTASKS", 1)) > 1:
        try:
            slurm = SLURMEnvironment()
        except RuntimeError as err:  # Lightning's own check of the srun options, said in one line
            raise ConfigError(f"SLURM: {' '.join(str(err).split())}") from None
        return Launch(int(env["SLURM_PROCID"]), True, int(env["SLURM_NTASKS"]), slurm.main_address, slurm.main_port)
    nodes = int((trainer or {}).get("num_nodes", 1) or 1)
    if "LOCAL_RANK" in env or int(env.get("NODE_RANK", 0) or 0) > 0 or nodes > 1:
        # By hand: LOCAL_RANK and WORLD_SIZE on every process, or NODE_RANK (and MASTER_ADDR) on each
        # node's one process, which lets Lightning start that node's others; node 0 leads.
        devices = processes({**(trainer or {}), "num_nodes": 1})
        node, local = int(env.get("NODE_RANK", 0) or 0), env.get("LOCAL_RANK")
        if local is not None:
            rank, size = node * devices + int(local), int(env.get("WORLD_SIZE", 1))
        else:
            rank, size = node, nodes
        return Launch(int(env.get("RANK", rank)), True, size, env.get("MASTER_ADDR", "127.0.0.1"),
                      int(env.get("MASTER_PORT", 29500)))
    return Launch()


def _connect(launch: Launch, master: bool):
    """The job channel: a TCPStore at the launcher's address (rank 0 hosts it unless torchrun's agent does)."""
    from torch.distributed import TCPStore

    return TCPStore(launch.address, launch.port, world_size=None, is_master=master and not launch.agent_store,
                    timeout=timedelta(seconds=300), wait_for_workers=False)


class Leader:
    """Rank 0's side of the job channel: it publishes each training job, and :meth:`stop` once at the end."""

    def __init__(self, launch: Launch):
        self.launch = launch
        self._next = 0
        # Opened now, not at the first training: the followers connect as they start, and would
        # give up on a store that appears only after the prepare stages.
        self._store = _connect(launch, master=True) if launch.size > 1 else None

    def publish(self, payload: bytes) -> None:
        if self._store is not None:
            self._store.set(_JOB_KEY.format(self._next), payload)
            self._next += 1

    def stop(self) -> None:
        """Tell the followers to exit, and wait (a while) until each has read it: the store they
        read may live in this process, and goes when it exits."""
        if self._store is None:
            return
        self._store.set(_JOB_KEY.format(self._next), STOP)
        try:
            self._store.wait([_ACK_KEY.format(rank) for rank in range(1, self.launch.size)], timedelta(seconds=STOP_WAIT_S))
        except Exception:  # noqa: BLE001 - a follower that died first is its launcher's to report
            pass


#: The leader of this process's run, when a launcher started several (set by ``vrkit run``).
LEADER: Leader | None = None


# -- running a job ---------------------------------------------------------------------------


def free_port() -> int:
    """A TCP port free on this host now, for one job's process group (rank 0 hosts it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


def _job_environment(port: int, local: bool) -> dict[str, str]:
    """This process's environment for a job: the launcher's rank variables, the job's own port, and,
    where Lightning starts every rank on this machine (``local``), this machine's address whatever
    ``MASTER_ADDR`` a shell left behind."""
    env = dict(os.environ)
    env["MASTER_PORT"] = str(port)
    if local:
        env["MASTER_ADDR"] = "127.0.0.1"
    else:
        env.setdefault("MASTER_ADDR", "127.0.0.1")
    env.pop(_AGENT_STORE_ENV, None)
    return env


def _run_job(job_path: Path, port: int, local: bool) -> int:
    """Run the job script on ``job_path`` with this process's rank variables; its exit code."""
    process = subprocess.Popen([sys.executable, "-m", JOB_MODULE, str(job_path)], env=_job_environment(port, local))
    try:
        return process.wait()
    except BaseException:  # an interrupt or a killed run: the training must not live on without it
        process.kill()
        process.wait()
        raise


class _RemoteTraceback(Exception):
    def __init__(self, text: str):
        super().__init__(text)

    def __str__(self) -> str:
        return "\n" + str(self.args[0])


def compute_in_processes(recipe: Recipe, stage: Stage, deps: Mapping[str, Path], out: Path) -> dict[str, Any]:
    """Compute ``stage`` in its DDP processes; rank 0 writes its outputs into ``out``; its summary.

    Raises:
        whatever the stage function raised on rank 0 (the remote traceback as its cause), or a
        :class:`VrkitError` when the processes died without finishing.
    """
    n = stage_processes(recipe, stage)
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="vrkit-ddp-") as folder:
        job_path = Path(folder) / JOB_FILE
        payload = pickle.dumps({"recipe": recipe, "stage": stage, "out": str(Path(out).resolve()), "port": port,
                                "deps": {k: str(Path(v).resolve()) for k, v in deps.items()}})
        job_path.write_bytes(payload)
        if LEADER is not None:  # the other ranks of an outside launcher run it too
            LEADER.publish(payload)
        code = _run_job(job_path, port, local=LEADER is None)
        result = Path(folder) / RESULT_FILE
        if not result.exists():
            raise VrkitError(f"stage {stage.id}: its {n} DDP training processes exited with code {code} before "
                             "finishing (see their output above); the stages finished before are kept")
        outcome = pickle.loads(result.read_bytes())
    if "error" in outcome:
        err = outcome["error"]
        raise err from _RemoteTraceback(outcome["traceback"])
    return outcome["summary"]


def _world_size() -> int:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return int(os.environ.get("WORLD_SIZE", 1))


def main(argv: list[str] | None = None) -> int:
    """The job script: run the stage function of JOB on this rank; rank 0 keeps the outputs."""
    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    from vrkit.runner.parallel import _picklable
    from vrkit.runner.stages import RUNNERS, StageContext

    job_path = Path((sys.argv[1:] if argv is None else argv)[0])
    job = pickle.loads(job_path.read_bytes())
    stage: Stage = job["stage"]
    scratch = Path(tempfile.mkdtemp(prefix="vrkit-rank-"))
    try:
        ctx = StageContext(job["recipe"], stage, {k: Path(v) for k, v in job["deps"].items()}, scratch)
        try:
            summary = RUNNERS[stage.kind](ctx)
            # The record says how the stage was computed: the report and the tests read it.
            outcome: dict[str, Any] = {"summary": {**summary, "processes": _world_size()}}
        except BaseException as err:  # noqa: BLE001 - handed back to the stage's process, as it is
            outcome = {"error": _picklable(err) if isinstance(err, Exception) else err,  # KeyboardInterrupt stays one
                       "traceback": "".join(traceback.format_exception(type(err), err, err.__traceback__))}
        if rank_zero_only.rank == 0:  # Lightning's global rank, set when the strategy set up
            if "summary" in outcome:
                out = Path(job["out"])
                for item in scratch.iterdir():
                    shutil.move(str(item), str(out / item.name))
            tmp = job_path.with_name(RESULT_FILE + ".tmp")
            tmp.write_bytes(pickle.dumps(outcome))
            tmp.replace(job_path.with_name(RESULT_FILE))
        return 0 if "summary" in outcome else 1
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


# -- the other ranks of an outside launcher --------------------------------------------------


def follow(launch: Launch) -> int:
    """Rank ``launch.rank`` > 0: run each job rank 0 publishes, until it says stop; the exit status."""
    from torch.distributed import DistError

    store = _connect(launch, master=False)
    n = 0
    with tempfile.TemporaryDirectory(prefix=f"vrkit-rank{launch.rank}-") as folder:
        while True:
            key = _JOB_KEY.format(n)
            try:
                # Rank 0 may be busy for hours with stages that need no other rank. One long wait, not
                # a loop of short ones: torch logs a line at every timeout. A rank 0 that dies closes
                # the store's socket, which ends the wait at once (under torchrun the agent ends us).
                store.wait([key], FOLLOWER_WAIT)
            except DistError as err:
                print(f"vrkit: rank {launch.rank}: lost rank 0's job channel at {launch.address}:{launch.port} "
                      f"({' '.join(str(err).split())[:160]})", file=sys.stderr)
                return 1
            payload = store.get(key)
            if payload == STOP:
                store.set(_ACK_KEY.format(launch.rank), b"1")
                return 0
            job_path = Path(folder) / f"job-{n}.pkl"
            job_path.write_bytes(payload)
            code = _run_job(job_path, pickle.loads(payload)["port"], local=False)
            if code != 0:
                return code
            n += 1

