"""The runner behind ``vrkit run``: computes a plan's stages, reusing finished ones, then the report.

Where each stage is computed (this process, ``--parallel`` workers, Ray tasks) is the executor's
business (:mod:`vrkit.runner.executors`); what is computed, reused and reported is decided here,
the same for every executor.

Each stage's output is a folder ``<out>/stages/<kind>/<slug>-<key>/`` (see
:mod:`vrkit.store`) written atomically with a ``done.json`` marker last. A stage whose
key already has a finished folder is reused, so a second run of the same recipe only rewrites
the report, an interrupted run resumes at the first unfinished stage, and changing one recipe
section reruns exactly the stages whose keys change (the plan's keys hash every input). Two runs
of the same recipe into one folder at once share the work: each stage is computed under a lock,
and the run that waited for it reuses the other's output (:meth:`StageStore.run`).

``--only PATTERN`` (``plan.select``) runs just the chosen stages; their dependencies must be
finished already (in the same output folder) unless ``--with-deps`` brings them into the plan.
The report is the exception: it always runs on whatever is finished and lists what is not.

Example:
    >>> from vrkit.recipes import load_recipe, build_plan  # doctest: +SKIP
    >>> recipe = load_recipe("recipes/smoke.yaml")  # doctest: +SKIP
    >>> execute(build_plan(recipe), recipe, recipe.outputs.dir)  # doctest: +SKIP
    0
"""

from __future__ import annotations

import functools
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from vrkit.errors import ConfigError, PluginFailure, VrkitError
from vrkit.recipes import Plan, Recipe, Stage
from vrkit.recipes.plan import STAGE_KINDS
from vrkit.runner.ddp import compute_in_processes, stage_processes
from vrkit.runner.executors import CHECKS, Executor, RunState, make_executor
from vrkit.runner.parallel import usable_cpus
from vrkit.runner.progress import Progress, format_seconds
from vrkit.store import LOCKS, STAGES_DIR, OutputError, StageStore, os_error, stages_dir
from vrkit.runner.stages import RUNNERS, StageContext

__all__ = ["execute", "StageStore", "OutputError", "stage_folders", "RunSummary", "check_run_folder"]



class RunSummary(dict):
    """What :func:`execute` did: ``{"ran": [ids], "reused": [ids], "seconds": float}`` (an int-like 0)."""

    def __int__(self) -> int:
        return 0


def stage_folders(plan: Plan, out_dir: str | os.PathLike, recipe: Recipe | None = None) -> dict[str, Path | None]:
    """Stage id -> its finished output folder (None when not done yet), in ``recipe``'s stage store."""
    store = StageStore(stages_dir(recipe, out_dir))
    return {s.id: store.find(s.key, s.kind) for s in plan}


#: What a run folder holds; a folder with anything else is not vrkit's to write into.
RUN_FOLDER_ENTRIES = {STAGES_DIR, "logs", "plots", "examples", "results.csv", "results.json", "report.md", "report.html"}


def _refuse_foreign(folder: Path, vrkits: Callable[[str], bool], what: str, earlier: str, key: str) -> None:
    """Refuse ``folder`` when it is a file, or holds an entry whose name ``vrkits`` does not claim for vrkit."""
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{what} {folder} is a file, not a folder; use an empty folder or {earlier}", key=key)
    if not folder.is_dir():
        return
    foreign = sorted(p.name for p in folder.iterdir() if not vrkits(p.name))
    if foreign:
        shown = ", ".join(repr(n) for n in foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise ConfigError(f"{what} {folder} holds files vrkit did not write ({shown}); use an empty folder or "
                          f"{earlier}", key=key)


def check_run_folder(out: Path) -> None:
    """Refuse an output folder that holds files vrkit did not write (``--out /``, a home folder)."""
    _refuse_foreign(out, lambda name: name in RUN_FOLDER_ENTRIES or (name.startswith(".") and name.endswith(".tmp")),
                    "output folder", "an earlier run's folder", "outputs.dir")


def _check_stage_folder(stages: Path) -> None:
    """Refuse a stages folder (``outputs.stages``, which runs may share) that holds anything but stage outputs."""
    _refuse_foreign(stages, lambda name: name in STAGE_KINDS or name in (LOCKS, CHECKS),
                    "stage folder", "an earlier run's stages folder", "outputs.stages")


def _check_cache_writable() -> None:
    """Refuse a render cache (``$VRKIT_CACHE``) that cannot be written before any stage runs."""
    from vrkit.cache import CACHE_ENV, cache_root

    root = cache_root()
    try:
        _check_writable(root)
    except OutputError:
        where = f"${CACHE_ENV}" if os.environ.get(CACHE_ENV) else "the default cache folder"
        blocker = next((p for p in [root, *root.parents] if p.exists()), root)
        reason = "is a file" if blocker.is_file() else "cannot be written"
        raise OutputError(f"render cache {root} ({where}): {blocker} {reason}; set {CACHE_ENV} to a folder this "
                          "user can write") from None


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise os_error(err, out) from None


def _leaves_no_empty_run_folder(run: Callable[..., RunSummary]) -> Callable[..., RunSummary]:
    """A run that fails before it finished anything removes the run folder it created, which
    then held only the empty lock files of the stages it tried (and empty folders)."""

    @functools.wraps(run)
    def wrapper(plan: Plan, recipe: Recipe, out_dir: str | os.PathLike, *args: Any, **kwargs: Any) -> RunSummary:
        out = Path(out_dir)
        fresh = not os.path.lexists(out)
        try:
            return run(plan, recipe, out_dir, *args, **kwargs)
        except BaseException:
            if fresh:
                _remove_scaffolding(out)
            raise

    return wrapper


def _remove_scaffolding(out: Path) -> None:
    """Remove ``out`` if it holds nothing but folders and files under ``stages/.locks/``."""
    if not out.is_dir():
        return
    locks = out / STAGES_DIR / LOCKS
    entries = sorted(out.rglob("*"), key=lambda p: len(p.parts), reverse=True)
    if any(not p.is_dir() and p.parent != locks for p in entries):
        return
    for path in entries + [out]:
        try:
            path.rmdir() if path.is_dir() and not path.is_symlink() else path.unlink()
        except OSError:  # another run began writing into it meanwhile: it is theirs now
            return


@_leaves_no_empty_run_folder
def execute(
    plan: Plan,
    recipe: Recipe,
    out_dir: str | os.PathLike,
    *,
    quiet: bool = False,
    stream: Any = None,
    force: Sequence[str] = (),
    jobs: int | None = None,
    parallel: int = 1,
    results: Sequence[str | os.PathLike] = (),
    executor: str | Executor = "local",
) -> RunSummary:
    """Run the stages of ``plan`` for ``recipe``, writing into ``out_dir``.

    Args:
        plan: from :func:`vrkit.recipes.build_plan` (possibly ``select``-ed with ``--only``).
        recipe: the validated recipe the plan was built from.
        out_dir: the run folder: the report files at the top, stage outputs under ``stages/``
            (or in the recipe's ``outputs.stages``, which other runs may share).
        quiet: no progress lines (Lightning's bar shows on a terminal only, unless
            ``trainer.enable_progress_bar`` says otherwise).
        stream: where progress goes (default stderr).
        force: ids of stages to redo even when finished.
        jobs: processes that render the prepare stages' frames, scene by scene, before the stages
            run (default :func:`default_jobs`: ``$VRKIT_JOBS``, else one per CPU, up to 8); 1 renders here.
        parallel: stages computed at once, each in a worker process, as soon as their inputs are
            finished (:mod:`vrkit.runner.parallel`); 1 computes them here, one after another.
        results: ``results.json`` files of other runs whose evaluations the report includes
            (``vrkit run --results``, which also leaves them out of ``plan``).
        executor: where the stages are computed (``--executor``): ``"local"`` (this process, or
            ``parallel`` workers of this machine), ``"ray"`` (Ray tasks on the cluster at
            ``RAY_ADDRESS``, or on a local Ray), or an :class:`~vrkit.runner.executors.Executor`.

    Returns:
        a :class:`RunSummary` (``int()`` is the exit status, 0).

    Raises:
        ConfigError: a selected stage depends on one that is neither finished nor selected.
        OutputError: the output folder cannot be written; nothing finished is touched.
        VrkitError: from a stage (unrenderable rig, empty split, ...), with one line.
    """
    out = Path(out_dir)
    if isinstance(executor, str):
        executor = make_executor(executor, parallel if executor == "local" or parallel > 1 else None)
    jobs = default_jobs() if jobs is None else jobs  # a bad $VRKIT_JOBS is refused before anything is written
    check_run_folder(out)
    stages = stages_dir(recipe, out)
    _check_stage_folder(stages)
    store = StageStore(stages)
    store.clean_stale()
    folders: dict[str, Path] = {}
    todo: list[Stage] = []
    reused: list[str] = []
    for stage in plan:
        # A stage whose input was found damaged runs again, even if its own output looks fine.
        stale = any(k in store.damaged for k in stage.dep_keys)
        found = None if stage.id in force or stale else store.find(stage.key, stage.kind)
        if (stale or stage.id in force) and stage.kind != "report":
            if stale:
                store.damaged.add(stage.key)
            store.discard(stage.key, stage.kind)  # so the new output replaces it
        if stage.kind != "report" and found is not None:
            folders[stage.id] = found
            reused.append(stage.id)
        else:
            todo.append(stage)
    # --only: every dependency must be done already or run now.
    planned = {s.id for s in todo}
    for stage in todo:
        if stage.kind == "report":  # reports what is finished and lists the rest as not run yet
            continue
        for dep, key in zip(stage.deps, stage.dep_keys):
            if dep in folders or dep in planned:
                continue
            found = store.find(key)
            if found is None:
                raise ConfigError(
                    f"stage {stage.id!r} needs {dep!r}, which is not finished in {stages}; run it first "
                    f"(--only {dep!r}) or add --with-deps"
                )
            folders[dep] = found

    if any(s.kind in ("prepare", "fit") for s in todo):  # they read data sets, which cache what they render
        _check_cache_writable()
    adapters: dict[str, Any] = {}  # one instance of each data set for the whole run
    _check_plugins(recipe, todo, adapters)
    # Only now: a refused --only must leave no empty output folder behind. The stage store first:
    # a shared one that cannot be written must not leave an empty run folder either.
    _check_writable(stages)
    _check_writable(out)
    progress = Progress([s.kind for s in todo], stream=stream, quiet=quiet, parallel=executor.slots)
    for stage_id in reused:
        _recorded_seconds(progress, store, folders[stage_id])
    if reused and not quiet:
        progress._print(f"{len(reused)} of {len(plan)} stages already done in {stages}; {len(todo)} to run")
    ran: list[str] = []
    t0 = time.perf_counter()
    run = RunState(recipe, store, out, folders, progress, adapters, quiet, ran, reused)
    try:
        if executor.renders_ahead:
            _render_ahead(recipe, todo, adapters, progress, jobs)
        executor.compute([s for s in todo if s.kind != "report"], run)
    finally:
        executor.close()
    for stage in [s for s in todo if s.kind == "report"]:  # on whatever is finished; it lists the rest
        progress.start(stage.id, stage.kind)
        start = time.perf_counter()
        from vrkit.report import write_report

        note = write_report(plan, recipe, out, {d: folders[d] for d in stage.deps if d in folders},
                            extra=folders, results=results)
        progress.finish(stage.kind, time.perf_counter() - start, note)
        ran.append(stage.id)
    total = time.perf_counter() - t0
    if not quiet:
        progress._print(f"finished {len(ran)} stage(s), reused {len(reused)}, in {format_seconds(total)}; outputs in {out}")
    return RunSummary(ran=ran, reused=reused, seconds=total)


def _count(stage: Stage, computed: bool, seconds: float, progress: Progress, ran: list[str], reused: list[str],
           named: bool = False) -> None:
    """Book a finished stage as run here, or as reused when another run computed it while this one waited."""
    (ran if computed else reused).append(stage.id)
    progress.finish(stage.kind, seconds, "" if computed else "computed by another run, reused",
                    stage_id=stage.id if named else "")


#: How ``--parallel`` starts its workers (tests fork, to keep their in-memory plugins and patches).
PARALLEL_CONTEXT = "spawn"


def _recorded_seconds(progress: Progress, store: StageStore, folder: Path) -> None:
    """Tell ``progress`` how long the finished stage in ``folder`` took; a record without it says nothing."""
    try:
        record = store.done(folder)
        progress.recorded(str(record["kind"]), float(record["seconds"]))
    except (OSError, ValueError, KeyError, TypeError):  # an estimate only: never fail a run over it
        pass


def _check_plugins(recipe: Recipe, todo: Sequence[Stage], adapters: dict[str, Any]) -> None:
    """Build the data adapters, the model and the synthesizers the stages to run will use, before any of them.

    The recipe's loader checks option names against a plugin's signature; only the plugin can
    judge the values (a negative width, an unknown variant, a data root without its tables), and
    only a built data set knows its splits. Built here, a refused value or a missing split fails
    the run in one line before anything is written, instead of at its first prepare, train or fit
    stage. The adapters go into ``adapters``, which the run's stages share, so none is built twice."""
    from vrkit.runner.stages import adapter_options_key, check_prepare_split

    for stage in todo:  # prepare and fit stages read a data set; a prepare stage's split must exist
        if stage.kind in ("prepare", "fit"):
            domain = stage.info.get("domain", "train")
            ctx = StageContext(recipe, stage, {}, Path(), adapters=adapters)  # builds each adapter once, into adapters
            adapter = _refusal_in_one_line(recipe, recipe.data.adapter_for(domain), adapter_options_key(recipe, domain),
                                           lambda: ctx.adapter(domain))
            if stage.kind == "prepare":
                check_prepare_split(recipe, stage, adapter)
    kinds = {s.kind for s in todo}
    refs = []
    if kinds & {"train", "evaluate"}:
        refs.append((recipe.model, "model.options", {"grid": recipe.grid}))
    if kinds & {"fit", "transform"}:
        names = {s.info.get("synthesizer") for s in todo if s.kind in ("fit", "transform")}
        refs += [(ref, f"synthesizers.{key}.options", {}) for key, ref in recipe.synthesizers.items() if key in names]
    import torch

    with torch.random.fork_rng(devices=[]):  # building draws initial weights: leave the stages' streams alone
        for ref, where, extra in refs:
            _refusal_in_one_line(recipe, ref, where, functools.partial(ref.create, **extra))


def _refusal_in_one_line(recipe: Recipe, ref: Any, where: str, build: Callable[[], Any]) -> Any:
    """``build()``; whatever a plugin raises that is not a vrkit error becomes one line naming ``where``
    and the files (or ``--set``) its options came from: the plugin does not say which option it refused."""
    try:
        return build()
    except VrkitError:
        raise
    except Exception as err:  # noqa: BLE001 - whatever the plugin raised, said in one line
        files = dict.fromkeys(recipe.file_of(f"{where}.{name}") for name in ref.options) or {recipe.file_of(where): None}
        raise ConfigError(f"{ref.kind} plugin {ref.name!r} refused its options {ref.options}: "
                          f"{type(err).__name__}: {err}", file=", ".join(f for f in files if f) or None, key=where) from err


JOBS_ENV = "VRKIT_JOBS"


#: The default never starts more render processes than this: each holds its scenes (a few hundred
#: MB), and a many-core GPU host would otherwise start one per core.
MAX_DEFAULT_JOBS = 8


def default_jobs() -> int:
    """Processes a run may render in: ``$VRKIT_JOBS``, else the CPUs this process may use (at most
    :data:`MAX_DEFAULT_JOBS`)."""
    text = os.environ.get(JOBS_ENV, "").strip()
    if text:
        try:
            return max(1, int(text))
        except ValueError:
            raise ConfigError(f"{JOBS_ENV}={text!r}: expected a whole number of processes") from None
    return max(1, min(usable_cpus(), MAX_DEFAULT_JOBS))


def _render_ahead(recipe: Recipe, todo: Sequence[Stage], adapters: dict[str, Any], progress: Progress, jobs: int) -> None:
    """Render what the prepare stages will read before they run: scene by scene, in ``jobs`` processes."""
    from vrkit.runner.stages import render_ahead_of

    prepares = [s for s in todo if s.kind == "prepare"]
    if not prepares:
        return
    start = time.perf_counter()
    progress.task(f"rendering the frames of {len(prepares)} prepare stage(s), scene by scene")
    done = render_ahead_of(recipe, prepares, adapters, jobs, progress.update)
    if done.frames:
        progress._print(f"rendered {done.frames} frame(s) of {done.scenes} scene(s) for {len(prepares)} prepare stage(s) "
                        f"in {format_seconds(time.perf_counter() - start)} ({done.processes} process(es))")


def _compute(recipe: Recipe, stage: Stage, folders: dict[str, Path], progress: Progress, adapters: dict[str, Any],
             out: Path, tmp: Path) -> dict[str, Any]:
    """Run ``stage`` into ``tmp`` (the store discards it on failure); return its ``done.json`` record."""
    start = time.perf_counter()
    ctx = StageContext(recipe, stage, {d: folders[d] for d in stage.deps}, tmp, progress.update, adapters=adapters)
    try:
        if stage_processes(recipe, stage) > 1:  # Lightning DDP: the training's own processes
            summary = compute_in_processes(recipe, stage, ctx.deps, tmp)
        else:
            summary = RUNNERS[stage.kind](ctx)
    except OSError as err:  # the path that failed, which may be outside the stage (the render cache)
        raise os_error(err, err.filename or tmp.parent) from None
    except PluginFailure as err:
        raise PluginFailure(f"stage {stage.id}: {err} ({_write_log(out, stage, err)})") from None
    except VrkitError:
        raise
    except Exception as err:  # a bug in plugin (or vrkit) code: one line here, the traceback in a file
        raise _failure(recipe, stage, err, out) from None
    return {"deps": list(stage.deps), "seconds": round(time.perf_counter() - start, 3),
            "info": _plain(stage.info), "summary": _plain(summary)}


LOGS_DIR = "logs"


def _stage_plugin(recipe: Recipe, stage: Stage):
    """The plugin a stage runs: its data set, synthesizer or model (None for the report)."""
    if stage.kind == "prepare":
        return recipe.data.adapter_for(stage.info.get("domain", "train"))
    if stage.kind in ("fit", "transform"):
        return recipe.synthesizers.get(stage.info.get("synthesizer", ""))
    if stage.kind in ("train", "evaluate"):
        return recipe.model
    return None


def _failure(recipe: Recipe, stage: Stage, err: Exception, out: Path) -> PluginFailure:
    """One line naming the stage and the plugin whose code raised ``err`` (or vrkit, when none of
    the plugin's frames is in the traceback), with the traceback written to ``<out>/logs/``."""
    import traceback

    ref = _stage_plugin(recipe, stage)
    frames = traceback.extract_tb(err.__traceback__)
    culprit = "vrkit"
    if ref is not None and ref.cls is not None:
        package = Path(sys.modules[ref.cls.__module__].__file__ or "").parent if ref.cls.__module__ in sys.modules else None
        inside = [f for f in frames if package is not None and Path(f.filename).is_relative_to(package)]
        culprit = f"{ref.kind} plugin {ref.name!r}" + (f" ({Path(inside[-1].filename).name}:{inside[-1].lineno})" if inside else "")
    message = " ".join(str(err).split()) or "(no message)"
    return PluginFailure(f"stage {stage.id}: {culprit} raised {type(err).__name__}: {message} ({_write_log(out, stage, err)})")


def _write_log(out: Path, stage: Stage, err: BaseException) -> str:
    """Write ``err``'s traceback to ``<out>/logs/<kind>-<stage>.log``; return where, for the message."""
    import traceback

    from vrkit.cache import atomic_write_text
    from vrkit.store import slug

    log = out / LOGS_DIR / f"{stage.kind}-{slug(stage.id)}.log"
    text = "".join(traceback.format_exception(type(err), err, err.__traceback__))
    try:
        log.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(log, f"stage {stage.id} ({stage.kind}, key {stage.key})\n{text}")
    except OSError:
        return "the traceback could not be written to the output folder"
    return f"full traceback in {log}"


def _plain(value: Any) -> Any:
    import json

    return json.loads(json.dumps(value, default=str))
