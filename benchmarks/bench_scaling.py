"""How the cost of each main stage grows with its work: 1x, 2x and 4x frames, cameras and pixels.

    .venv/bin/python benchmarks/bench_scaling.py [--scenes 2] [--frames-per-scene 8] [--steps 6]
        [--fit-steps 6] [--scales 1,2,4] [--axes frames,cameras,size] [--rounds 1]
        [--no-ddp] [--no-ray] [--ddp-steps 30] [--timeout 300]

The workload is ``recipes/smoke.yaml`` (the built-in procedural world, the nuScenes front camera
at 176x96, compact LSS) with one target (pitch -4), a homography and a Worldsheet NVS
experiment at fraction 1. Each stage is run through the function ``vrkit run`` calls for it
(``vrkit.runner.stages``: ``render_ahead`` of the prepare stage's frames, ``run_prepare``,
the Worldsheet synthesizer's ``fit``, ``run_transform``, ``training_setup`` + ``trainer.fit``,
``run_evaluate``) on the same data, and at three scales of one work axis at a time:

- frames: the training split's scenes (``--scenes`` x 1, 2, 4, ``--frames-per-scene`` each);
  for the train and fit steps, the frames in one step (the batch: 4 and 2 frames at 1x);
- cameras: 1, 2 and 4 cameras of the nuScenes rig (CAM_FRONT, then FRONT_LEFT, FRONT_RIGHT,
  BACK), every stage seeing all of them;
- size: 176x96, 248x136 and 352x192 pixels per camera (1x, 2x, 4x the pixels).

Measured per stage (wall clock, ``time.perf_counter``):
- render: the prepare stage's frames rendered into an empty frame cache in this process
  (``--jobs 1``), scenes loaded from the USD stage cache (authoring the towns, a one-off of the
  first run on a machine, is not counted); unit: one camera image of one frame;
- prepare: ``run_prepare`` on the rendered frames (cache read, BEV labels, packing, writing
  ``frames.pt``); unit: frame;
- fit (Worldsheet): the median step of ``synth.fit`` (a Lightning callback times each step, the
  first one left out), at ``--fit-steps`` steps; unit: frame in a step;
- transform (homography, worldsheet): the whole ``run_transform`` stage, every frame
  re-rendered into the target (fraction 1, the stage's two example pictures included); unit: frame;
- train step: the median step of ``trainer.fit`` on ``training_setup``'s task and loader (as
  ``benchmarks/bench_training_step.py``), first step left out; unit: frame in a step;
- evaluate: ``run_evaluate`` of the trained model (``--steps`` steps) on the training split's
  prepared frames (the same cost per frame as a test split: nothing else is rendered); unit: frame.

For every stage and axis it prints time per unit at each scale, the ratio of each scale's time
to the 1x run (the baseline, run in this process), the fitted exponent (least-squares slope of
log time against log work: 1 is linear), the fixed and marginal costs of the straight line
``time = fixed + marginal x work`` through the three points, the peak memory, and a verdict
saying where growth stops being linear and which measured cost explains it.

Peak memory is this process's peak resident set during the stage above what it held just before
(Linux ``VmHWM``, reset through ``/proc/self/clear_refs`` before each stage, after ``gc`` and
``malloc_trim``), so it counts torch's and Embree's native buffers, which ``tracemalloc`` does
not see. The processes axis runs ``vrkit run`` in child processes; their peak is that of the
sum of the resident sets of the whole process tree, sampled every 50 ms.

Processes (1, 2):
- DDP: ``train/source`` of the same recipe trained by ``vrkit run --only train/source`` with
  ``--set trainer.accelerator=cpu --set trainer.devices=N --set trainer.strategy=ddp`` (N = 1, 2;
  ``train.batch_size`` is the global batch, so both take the same samples per step), after an
  untimed run of its prepare stage into a shared stage store; the time of a step is the train
  stage's own ``seconds`` in ``done.json`` over its steps, beside the command's wall time.
- Ray: the recipe's train and evaluate stages (three trainings, five evaluations, the report)
  with ``vrkit run --executor ray`` and ``--executor local``, each with ``--parallel 1`` and
  ``2`` (stages at once, each with that share of the CPU threads), after an untimed run of the
  prepare stages into the shared store; each run under a seed of its own so that no run reuses
  another's trainings. A local Ray is started by each run (``RAY_ADDRESS`` unset).
Both are skipped with one line when this build of vrkit lacks the feature.

Every figure in this file's output is from one machine at one time: time it while nothing else
runs (the figures in docs/scaling.md say where they come from).
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench_training_step import step_clock  # this folder is the script's first path entry

HERE = Path(__file__).resolve().parent
RECIPE = HERE.parent / "recipes" / "smoke.yaml"
CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK")
SIZES = {1: (176, 96), 2: (248, 136), 4: (352, 192)}  # pixels x1, x1.996, x4 (multiples of LSS's stride 8)
STAGES = ("render", "prepare", "fit worldsheet", "transform homography", "transform worldsheet", "train step", "evaluate")
#: What grows with each axis, said once per axis in the output.
AXIS_WORK = {"frames": "frames (scenes x frames per scene; frames per step for fit and train)",
             "cameras": "cameras per frame", "size": "pixels per image"}


# -- memory ------------------------------------------------------------------------------------


def _status_kb(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _trim() -> None:
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class Peak:
    """Peak resident memory of this process inside the block, above what it held on entry (MB)."""

    def __enter__(self) -> "Peak":
        gc.collect()
        _trim()
        self.before = _status_kb("VmRSS")
        try:
            Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
            self.ok = self.before is not None
        except OSError:
            self.ok = False
        self.mb: float | None = None
        return self

    def __exit__(self, *exc) -> None:
        hwm = _status_kb("VmHWM")
        if self.ok and hwm is not None:
            self.mb = max(0, hwm - self.before) / 1024


def tree_rss_kb(root: int) -> int:
    """Resident memory of process ``root`` and all its descendants (kB), from /proc."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    page_kb = os.sysconf("SC_PAGE_SIZE") // 1024
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            pid, ppid = int(entry), int(fields[1])
            rss[pid] = int(fields[21]) * page_kb
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(pid)
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0)
        todo.extend(children.get(pid, []))
    return total


def run_child(cmd: list[str], timeout: float, env: dict | None = None) -> tuple[int | None, float, float, str]:
    """Run ``cmd`` in its own session; ``(exit status or None on timeout, wall s, peak tree MB, output tail)``."""
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
                            env={**os.environ, **(env or {})})
    peak = [0]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], tree_rss_kb(proc.pid))
            done.wait(0.05)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        out, _ = proc.communicate(timeout=timeout)
        code: int | None = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)  # the child's own session: it and what it started, nothing else
        out, _ = proc.communicate()
        code = None
    done.set()
    sampler.join()
    return code, time.perf_counter() - start, peak[0] / 1024, "\n".join((out or "").strip().splitlines()[-5:])


# -- the workload --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Config:
    scenes: int
    frames_per_scene: int
    cameras: int
    size: tuple[int, int]
    batch: int       # frames per train step
    fit_batch: int   # frames per Worldsheet fit step

    @property
    def frames(self) -> int:
        return self.scenes * self.frames_per_scene

    def name(self) -> str:
        return f"s{self.scenes}f{self.frames_per_scene}c{self.cameras}_{self.size[0]}x{self.size[1]}_b{self.batch}"


def scaled(base: Config, axis: str, scale: int) -> Config:
    if axis == "frames":
        return replace(base, scenes=base.scenes * scale, batch=base.batch * scale, fit_batch=base.fit_batch * scale)
    if axis == "cameras":
        return replace(base, cameras=base.cameras * scale)
    if axis == "size":
        return replace(base, size=SIZES[scale])
    raise ValueError(axis)


def work(cfg: Config, axis: str, stage: str) -> tuple[float, str]:
    """The stage's units of work at ``cfg`` and their name: frames (frames in a step for fit and
    train) on the frames axis, camera images on the cameras axis, megapixels on the size axis;
    render counts images on every axis."""
    step = stage in ("train step", "fit worldsheet")
    n = float((cfg.batch if stage == "train step" else cfg.fit_batch) if step else cfg.frames)
    unit = "frame"
    if axis in ("cameras", "size") or stage == "render":
        n, unit = n * cfg.cameras, "image"
    if axis == "size":
        n, unit = n * cfg.size[0] * cfg.size[1] / 1e6, "Mpx"
    return n, unit + ("/step" if step else "")


def overrides(cfg: Config, rig_file: Path, tmp: Path, steps: int, fit_steps: int) -> list[str]:
    w, h = cfg.size
    return [
        f"data.options.scenes={{train: {cfg.scenes}, val: 1, test: 1}}",
        f"data.options.frames_per_scene={cfg.frames_per_scene}",
        "data.options.lidar=false",
        f"rigs.source={{file: {rig_file}, resize: [{w}, {h}]}}",
        "rigs.targets=[{perturb: {pitch: -4}}]",
        "rigs.sweeps=[]",
        f"train.batch_size={cfg.batch}",
        f"train.max_steps={steps}",
        "train.num_workers=0",
        "experiments=[{kind: source}, {kind: nvs, synthesizer: homography, fractions: [1.0]}, "
        "{kind: nvs, synthesizer: worldsheet, fractions: [1.0]}]",
        f"synthesizers={{homography: {{name: homography, options: {{}}}}, worldsheet: {{name: worldsheet, "
        f"options: {{max_steps: {fit_steps}, batch_size: {cfg.fit_batch}}}}}}}",
        "trainer.enable_progress_bar=false",
        "outputs.plots=false", "outputs.html=false", "outputs.examples=0",
        f"outputs.dir={tmp / 'run'}",
    ]


def rig_file(tmp: Path, cameras: int) -> Path:
    from vrkit.rig import RigSpec, preset

    six = preset("nuscenes_6cam")
    rig = RigSpec(f"nuscenes_{cameras}cam", tuple(six.camera(name) for name in CAMERAS[:cameras]))
    return rig.save(tmp / f"rig_{cameras}cam.yaml")




def measure_config(cfg: Config, tmp: Path, steps: int, fit_steps: int, round_: int) -> dict[str, tuple[float, float | None]]:
    """``{stage: (seconds per measurement, peak MB)}`` of every stage at ``cfg``."""
    import lightning as L
    import torch

    from vrkit.cache import cache_root
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.render.frames import render_ahead
    from vrkit.runner import stages as S
    from vrkit.training.quiet import quiet_lightning

    work_dir = tmp / f"{cfg.name()}-r{round_}"
    work_dir.mkdir(parents=True)
    recipe = load_recipe(str(RECIPE), overrides(cfg, rig_file(tmp, cfg.cameras), work_dir, steps, fit_steps))
    plan = build_plan(recipe)
    adapters: dict = {}
    folders: dict[str, Path] = {}
    out: dict[str, tuple[float, float | None]] = {}

    def ctx(stage_id: str, deps: dict[str, Path] | None = None) -> "S.StageContext":
        stage = plan[stage_id]
        folder = work_dir / stage_id.replace("/", "_")
        folder.mkdir()
        deps = deps if deps is not None else {d: folders[d] for d in stage.deps}
        return S.StageContext(recipe=recipe, stage=stage, deps=deps, out=folder, adapters=adapters)

    prep_id = "prepare/source/train"
    fit_id = "fit/worldsheet"
    transforms = {name: next(s.id for s in plan.of_kind("transform") if s.info["synthesizer"] == name)
                  for name in ("homography", "worldsheet")}

    # render: the prepare stage's frames into an empty frame cache, scenes loaded from the stage cache
    frames = S.prepare_frames(S.StageContext(recipe, plan[prep_id], {}, Path(), adapters=adapters))
    shutil.rmtree(cache_root() / "procedural" / "frames", ignore_errors=True)
    frames.loader._memo.clear()  # scenes loaded by an earlier measurement would otherwise be free
    with Peak() as peak:
        t = time.perf_counter()
        render_ahead([frames], workers=1)
        seconds = time.perf_counter() - t
    out["render"] = (seconds, peak.mb)

    c = ctx(prep_id)
    with Peak() as peak:
        t = time.perf_counter()
        S.run_prepare(c)
        seconds = time.perf_counter() - t
    out["prepare"] = (seconds, peak.mb)
    folders[prep_id] = c.out

    # fit: the synthesizer's own fit, as run_fit calls it, with a step clock
    c = ctx(fit_id)
    L.seed_everything(0, workers=True, verbose=False)
    synth = recipe.synthesizers["worldsheet"].create()
    clock = step_clock()
    with Peak() as peak, quiet_lightning():
        synth.fit(S.source_train_frames(c), trainer={**recipe.fit_trainer, "enable_progress_bar": False, "callbacks": [clock]})
    out["fit worldsheet"] = (statistics.median(clock.times[1:] or clock.times) / 1000, peak.mb)
    torch.save(synth.state_dict(), c.out / S.SYNTH_FILE)
    folders[fit_id] = c.out

    for name, stage_id in transforms.items():
        c = ctx(stage_id)
        with Peak() as peak:
            t = time.perf_counter()
            S.run_transform(c)
            seconds = time.perf_counter() - t
        out[f"transform {name}"] = (seconds, peak.mb)

    c = ctx("train/source")
    L.seed_everything(0, workers=True, verbose=False)
    setup = S.training_setup(c)
    clock = step_clock()
    options = dict(setup.trainer_options, max_steps=steps, callbacks=[clock], enable_progress_bar=False)
    with Peak() as peak, quiet_lightning():
        L.Trainer(**options).fit(setup.task, train_dataloaders=setup.loader)
    out["train step"] = (statistics.median(clock.times[1:] or clock.times) / 1000, peak.mb)
    S._save_model(c, setup.model)
    folders["train/source"] = c.out

    c = ctx("evaluate/source/source", deps={"train/source": folders["train/source"], prep_id: folders[prep_id]})
    with Peak() as peak:
        t = time.perf_counter()
        S.run_evaluate(c)
        seconds = time.perf_counter() - t
    out["evaluate"] = (seconds, peak.mb)
    shutil.rmtree(work_dir, ignore_errors=True)
    return out


def author_scenes(configs: list[Config], tmp: Path, steps: int, fit_steps: int) -> None:
    """Write every scene's USD stage into the stage cache, untimed: a machine's first run authors
    them once, and every later run (and every measurement here) only reads them."""
    from vrkit.rig import RigSpec
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.runner import stages as S
    from vrkit_procedural import SceneSpec, scene_stage

    seen = set()
    for cfg in configs:
        recipe = load_recipe(str(RECIPE), overrides(cfg, rig_file(tmp, cfg.cameras), tmp, steps, fit_steps))
        plan = build_plan(recipe)
        frames = S.prepare_frames(S.StageContext(recipe, plan["prepare/source/train"], {}, Path(), adapters={}))
        for e in frames.entries:
            key = json.dumps(e.scene, sort_keys=True, default=str)
            if key not in seen:
                seen.add(key)
                scene_stage(SceneSpec(**e.scene["spec"]), RigSpec.from_dict(e.scene["rig"]))


# -- analysis ------------------------------------------------------------------------------------


def exponent(ws: list[float], ts: list[float]) -> float:
    x, y = np.log(ws), np.log(ts)
    return float(np.polyfit(x, y, 1)[0])


def line(ws: list[float], ts: list[float]) -> tuple[float, float]:
    """``(fixed, marginal)`` of the least-squares line time = fixed + marginal x work."""
    b, a = np.polyfit(np.asarray(ws), np.asarray(ts), 1)
    return float(a), float(b)


#: What each stage does once, whatever the axis (read from the code): where a fixed cost can come from.
WHY_FIXED = {
    "render": "loading each scene (reading its USD stage, building its BVH) once for all its frames and cameras",
    "prepare": "building the adapter's frame list and the label rasteriser, and one torch.save of frames.pt",
    "fit worldsheet": "the optimiser step over the network's weights and Lightning's per-step hooks",
    "transform homography": "the stage's two example target views, rendered from their scenes, and a sampling grid per calibration",
    "transform worldsheet": "the stage's two example target views, rendered from their scenes, and loading the fitted network",
    "train step": "the optimiser step over the model's weights and Lightning's per-step hooks",
    "evaluate": "loading the model and building the loader and the metrics",
}


def verdict(stage: str, ws: list[float], ts: list[float], mem: list[float | None]) -> str:
    k = exponent(ws, ts)
    fixed, marginal = line(ws, ts)
    local = [math.log(ts[i + 1] / ts[i]) / math.log(ws[i + 1] / ws[i]) for i in range(len(ws) - 1)]
    steps = ", ".join(f"{ws[i] / ws[0]:.2g}x->{ws[i + 1] / ws[0]:.2g}x {e:.2f}" for i, e in enumerate(local))
    if any(e < 0 for e in local):
        return (f"time fell while the work grew (local exponents {steps}): the machine's noise is larger than "
                "the work's cost here; rerun on an idle machine")
    if local and max(local) > 1.15 and min(local) < 0.85:
        return (f"irregular (local exponents {steps}): one step grows faster than linear and the other slower, "
                "which a fixed cost or a cache effect alone does not give; most likely noise: rerun on an idle machine or with --rounds 2")
    if abs(k - 1) <= 0.1 and all(abs(e - 1) <= 0.15 for e in local):
        return f"linear (local exponents {steps})"
    if (k < 0.9 or (local and local[0] < 0.85)) and fixed > 0:
        share = fixed / ts[0] if fixed > 0 else 0.0
        return (f"sublinear (local exponents {steps}): a fixed cost of {fixed:.3g} s ({share:.0%} of the 1x time) is shared "
                f"by more work as it grows; what this stage does once: {WHY_FIXED[stage]}")
    growth = [ts[i] / ws[i] / (ts[0] / ws[0]) for i in range(len(ws))]
    mem_note = ""
    if all(m is not None for m in mem):
        l3 = _l3_mb()
        crossed = l3 is not None and mem[-1] > l3 >= mem[0]
        mem_note = f"; peak memory {mem[0]:.0f} -> {mem[-1]:.0f} MB" + (
            f" (largest CPU cache {l3:.0f} MB: {'crossed' if crossed else 'not crossed'} on the way)" if l3 else "")
    where = next((f"{ws[i]:.2g}x" for i, e in enumerate(local) if e > 1.15), f"{ws[-1]:.2g}x")
    return (f"superlinear from {where} (local exponents {steps}): time per unit at {ws[-1]:.2g}x is "
            f"{growth[-1]:.2f}x the 1x one{mem_note}; a loaded machine also looks superlinear: rerun when idle")


def _l3_mb() -> float | None:
    """The size of the largest CPU cache (MB), from sysfs; None where unknown."""
    sizes = []
    for f in Path("/sys/devices/system/cpu/cpu0/cache").glob("index*/size"):
        try:
            text = f.read_text().strip()
            sizes.append(float(text[:-1]) / 1024 if text.endswith("K") else float(text[:-1]) if text.endswith("M") else float(text) / 2**20)
        except (OSError, ValueError, IndexError):
            continue
    return max(sizes) if sizes else None


def fmt_unit(seconds: float, unit: str) -> str:
    """Time per unit, in ms below 1 s."""
    return f"{seconds * 1e3:.3g} ms/{unit}" if seconds < 1 else f"{seconds:.3g} s/{unit}"


def fmt_s(s: float) -> str:
    return f"{s * 1e3:8.1f} ms" if s < 10 else f"{s:8.2f} s "


SUMMARY: list[str] = []


def print_axis(axis: str, base: Config, results: dict[int, dict[str, list[tuple[float, float | None]]]], scales: list[int]) -> None:
    print(f"\n== axis: {axis} ({AXIS_WORK[axis]}); baseline: the 1x run in this process")
    for stage in STAGES:
        units = [work(scaled(base, axis, s), axis, stage) for s in scales]
        ws = [w for w, _ in units]
        rel = [w / ws[0] for w in ws]
        unit = units[0][1]
        runs = [results[s][stage] for s in scales]
        ts = [statistics.median(t for t, _ in r) for r in runs]
        mem = [max((m for _, m in r if m is not None), default=None) for r in runs]
        print(f"  {stage}")
        for s, w, t, m, r in zip(scales, ws, ts, mem, runs):
            spread = f" [{fmt_s(min(x for x, _ in r)).strip()}-{fmt_s(max(x for x, _ in r)).strip()}]" if len(r) > 1 else ""
            memtxt = f"{m:6.0f} MB" if m is not None else "   n/a"
            print(f"    {s}x {scaled_label(scaled(base, axis, s), axis, stage):<22} {fmt_s(t)}{spread}  "
                  f"{fmt_unit(t / w, unit):>22}  ratio to 1x {t / ts[0]:5.2f}  peak +{memtxt}")
        if len(scales) >= 2:
            fixed, marginal = line(rel, ts)
            word = verdict(stage, rel, ts, mem)
            print(f"    exponent {exponent(rel, ts):.2f}; time = {fmt_s(fixed).strip()} + {fmt_s(marginal).strip()} x (work / 1x work); "
                  f"{word}")
            per = " / ".join(fmt_unit(t / w, unit) for t, w in zip(ts, ws))
            peaks = " / ".join("n/a" if m is None else f"{m:.0f}" for m in mem)
            SUMMARY.append(f"| {stage} | {axis} | {fmt_s(ts[0]).strip()} | {per} | {exponent(rel, ts):.2f} | "
                           f"{fmt_s(fixed).strip()} | {peaks} | {word.split(' (')[0]} |")


def scaled_label(cfg: Config, axis: str, stage: str) -> str:
    if axis == "frames":
        if stage == "train step":
            return f"{cfg.batch} frames/step"
        if stage == "fit worldsheet":
            return f"{cfg.fit_batch} frames/step"
        return f"{cfg.frames} frames" if stage != "render" else f"{cfg.frames} x {cfg.cameras} images"
    if axis == "cameras":
        return f"{cfg.cameras} camera(s)"
    return f"{cfg.size[0]}x{cfg.size[1]}"


# -- processes: DDP and Ray --------------------------------------------------------------------


def ddp_available() -> str | None:
    """None when this build runs DDP trainings, else why not (one line)."""
    import importlib.util

    if importlib.util.find_spec("vrkit.runner.ddp") is not None:
        return None
    return "DDP not available in this build (no vrkit.runner.ddp: a DDP run would deadlock, issue 30 part 1)"


def ray_available() -> str | None:
    help_text = subprocess.run(vrkit_cmd() + ["run", "--help"], capture_output=True, text=True).stdout
    if "--executor" not in help_text:
        return "Ray executor not available in this build (vrkit run has no --executor)"
    try:
        import ray  # noqa: F401
    except ImportError:
        return "Ray executor not available: ray is not installed (pip install 'vrkit[ray]')"
    return None


def vrkit_cmd() -> list[str]:
    exe = Path(sys.executable).with_name("vrkit")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "import sys; from vrkit.cli.main import main; sys.exit(main())"]


def processes_rows(base: Config, tmp: Path, ddp_steps: int, timeout: float, do_ddp: bool, do_ray: bool, rounds: int = 1) -> None:
    print("\n== axis: processes (1, 2): the same work in one and in two processes; baseline: 1 process, "
          "run by this benchmark on this machine")
    store = tmp / "proc-stages"
    common = overrides(replace(base, batch=max(base.batch, 4)), rig_file(tmp, base.cameras), tmp / "proc", ddp_steps, 4)
    common = [o for o in common if not o.startswith("outputs.dir")] + [f"outputs.stages={store}"]

    def cmd(extra: list[str], *flags: str) -> list[str]:
        out = vrkit_cmd() + ["run", str(RECIPE), *flags]
        for o in common + extra:
            out += ["--set", o]
        return out

    def prepare(run_dir: Path, patterns: list[str]) -> bool:
        args = [a for p in patterns for a in ("--only", p)]
        code, wall, _, tail = run_child(cmd([f"outputs.dir={run_dir}"], *args, "--with-deps"), timeout)
        if code != 0:
            print(f"  preparing the data failed (exit {code}): {tail.splitlines()[-1] if tail else ''}")
        return code == 0

    if not do_ddp:
        print("  DDP: skipped (--no-ddp)")
    elif (why := ddp_available()) is not None:
        print(f"  DDP: {why}")
    elif prepare(tmp / "proc-prep", ["prepare/source/train"]):
        rows: dict[int, list[tuple[float, float, float]]] = {1: [], 2: []}
        seed = 1
        for r in range(rounds):  # the settings take turns, in alternating order, so a busy machine slows both alike
            for n in ((1, 2) if r % 2 == 0 else (2, 1)):
                run_dir = tmp / f"ddp-{seed}"
                extra = [f"outputs.dir={run_dir}", f"seeds=[{seed}]", "trainer.accelerator=cpu", f"trainer.devices={n}",
                         "trainer.strategy=ddp"]
                seed += 1
                code, wall, peak, tail = run_child(cmd(extra, "--only", "train/source"), timeout)
                if code != 0:
                    state = "timed out" if code is None else f"exit {code}"
                    print(f"  DDP {n} process(es): failed ({state}): {tail.splitlines()[-1] if tail else ''}")
                    continue
                seconds = _train_seconds(store, common + extra)
                if seconds is None:
                    print(f"  DDP {n} process(es): the run finished but left no train/source stage in {store}")
                    continue
                rows[n].append((wall, seconds, peak))
        if rows[1]:
            s1 = statistics.median(x[1] for x in rows[1])
            for n, runs in rows.items():
                if not runs:
                    continue
                seconds, wall, peak = (statistics.median(x[1] for x in runs), statistics.median(x[0] for x in runs),
                                       max(x[2] for x in runs))
                spread = f" [{min(x[1] for x in runs):.2f}-{max(x[1] for x in runs):.2f}]" if len(runs) > 1 else ""
                print(f"  DDP {n} process(es), global batch {max(base.batch, 4)}: train stage {seconds:.2f} s{spread} = "
                      f"{seconds / ddp_steps * 1e3:.0f} ms/step; command {wall:.1f} s; peak {peak:.0f} MB (process tree)  "
                      f"ratio to 1 process {seconds / s1:.2f} (speed-up {s1 / seconds:.2f}x, ideal {n}x)")
            if rows[2]:
                k = math.log(statistics.median(x[1] for x in rows[2]) / s1) / math.log(2)
                print(f"    exponent of time vs processes {k:.2f} (ideal -1; 0: no gain); a step's time is the train stage's "
                      f"trainer.fit time over its steps, Lightning's set-up of the processes included; median of {rounds} run(s) each")

    if not do_ray:
        print("  Ray: skipped (--no-ray)")
    elif (why := ray_available()) is not None:
        print(f"  Ray: {why}")
    elif prepare(tmp / "ray-prep", ["prepare/*"]):
        walls: dict[str, list[tuple[float, float]]] = {}
        runs = [(f"{name} executor, --parallel {n}", ["--executor", name, "--parallel", str(n)])
                for n in (1, 2) for name in ("local", "ray")]
        seed = 100
        for r in range(rounds):
            for label, flags in (runs if r % 2 == 0 else runs[::-1]):
                run_dir = tmp / f"ray-{seed}"
                extra = [f"outputs.dir={run_dir}", f"seeds=[{seed}]", f"train.max_steps={ddp_steps}",
                         "experiments=[{kind: source}, {kind: source_star}, {kind: oracle}]"]
                seed += 1
                env = {"RAY_ADDRESS": ""} if "ray" in flags else None  # a local Ray for the run, whatever the shell has
                code, wall, peak, tail = run_child(cmd(extra, *flags), timeout, env=env)
                if code != 0:
                    state = "timed out" if code is None else f"exit {code}"
                    print(f"  {label}: failed ({state}): {tail.splitlines()[-1] if tail else ''}")
                    continue
                walls.setdefault(label, []).append((wall, peak))
        med = {label: statistics.median(w for w, _ in v) for label, v in walls.items()}
        base_label = "local executor, --parallel 1"
        if base_label in med:
            for label, _ in runs:
                if label not in med:
                    continue
                same = med.get(label.replace("ray", "local"))
                vs = f", ray / local at the same --parallel {med[label] / same:.2f}" if "ray" in label and same else ""
                peak = max(p for _, p in walls[label])
                print(f"  {label:<30} 3 trainings of {ddp_steps} steps, 5 evaluations, the report: {med[label]:6.1f} s (the command), "
                      f"peak {peak:5.0f} MB (process tree); ratio to local --parallel 1 {med[label] / med[base_label]:.2f}{vs}")
            print(f"    median of {rounds} run(s) each; the command's time includes its start-up (imports, plan, data adapters) "
                  "and, for Ray, starting a local Ray and checking the store from each node")


def _train_seconds(store: Path, overrides_: list[str]) -> float | None:
    """The ``seconds`` the finished train/source stage of the recipe with ``overrides_`` recorded
    in ``store`` (its ``done.json`` summary: ``trainer.fit`` alone, without start-up and data)."""
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.runner import StageStore

    stage = build_plan(load_recipe(str(RECIPE), overrides_))["train/source"]
    folder = StageStore(store).find(stage.key, stage.kind)
    if folder is None:
        return None
    try:
        return float(json.loads((folder / "done.json").read_text())["summary"]["seconds"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


# -- main --------------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=2, help="training scenes at 1x (frames axis: x1, x2, x4)")
    parser.add_argument("--frames-per-scene", type=int, default=8)
    parser.add_argument("--batch", type=int, default=4, help="frames per train step at 1x")
    parser.add_argument("--fit-batch", type=int, default=2, help="frames per Worldsheet fit step at 1x")
    parser.add_argument("--steps", type=int, default=6, help="train steps per measurement (the first is left out)")
    parser.add_argument("--fit-steps", type=int, default=6, help="Worldsheet fit steps per measurement (the first is left out)")
    parser.add_argument("--scales", default="1,2,4")
    parser.add_argument("--axes", default="frames,cameras,size")
    parser.add_argument("--rounds", type=int, default=1, help="rounds over every configuration (interleaved)")
    parser.add_argument("--no-warmup", action="store_true", help="leave out the untimed warm-up run")
    parser.add_argument("--no-ddp", action="store_true")
    parser.add_argument("--no-ray", action="store_true")
    parser.add_argument("--ddp-steps", type=int, default=30, help="train steps of the DDP and Ray runs")
    parser.add_argument("--timeout", type=float, default=300, help="seconds before a DDP or Ray run is stopped")
    args = parser.parse_args()
    scales = [int(s) for s in args.scales.split(",")]
    axes = [a for a in args.axes.split(",") if a]
    for a in axes:
        if a not in AXIS_WORK:
            parser.error(f"unknown axis {a!r}; expected some of {', '.join(AXIS_WORK)}")
    if scales[0] != 1 or any(s not in SIZES for s in scales):
        parser.error("--scales: 1 first, then some of 2, 4")

    start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="vrkit-bench-scaling-"))
    os.environ.setdefault("VRKIT_CACHE", str(Path(tempfile.gettempdir()) / "vrkit-bench-cache"))
    import torch

    base = Config(args.scenes, args.frames_per_scene, 1, SIZES[1], args.batch, args.fit_batch)
    configs: dict[Config, list[tuple[str, int]]] = {}
    for axis in axes:
        for s in scales:
            configs.setdefault(scaled(base, axis, s), []).append((axis, s))
    print(f"bench_scaling: {RECIPE.relative_to(HERE.parent)} workload, torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"{os.cpu_count()} CPUs; 1x = {base.frames} frames ({base.scenes} scenes x {base.frames_per_scene}), {base.cameras} camera, "
          f"{base.size[0]}x{base.size[1]}, {base.batch} frames per train step, {base.fit_batch} per fit step; "
          f"{len(configs)} configurations x {args.rounds} round(s); wall clock")
    try:
        t = time.perf_counter()
        author_scenes(list(configs), tmp, args.steps, args.fit_steps)
        if not args.no_warmup:  # first-call costs (imports, allocator, Embree and oneDNN set-up) out of the 1x runs
            measure_config(replace(base, scenes=1, frames_per_scene=2, batch=2, fit_batch=2), tmp, 3, 3, -1)
        print(f"  scenes authored{'' if args.no_warmup else ' and one warm-up run'} in {time.perf_counter() - t:.0f} s (not counted)",
              flush=True)
        measured: dict[Config, dict[str, list]] = {c: {st: [] for st in STAGES} for c in configs}
        for r in range(args.rounds):
            for cfg in configs:  # every configuration once per round: a busy machine slows them alike
                t = time.perf_counter()
                got = measure_config(cfg, tmp, args.steps, args.fit_steps, r)
                for st, v in got.items():
                    measured[cfg][st].append(v)
                print(f"  measured {cfg.name()} (round {r + 1}) in {time.perf_counter() - t:.0f} s", flush=True)
        for axis in axes:
            print_axis(axis, base, {s: measured[scaled(base, axis, s)] for s in scales}, scales)
        print(f"\n== summary (Markdown), scales {' / '.join(f'{s}x' for s in scales)}")
        print("| stage | axis | time at 1x | time per unit | exponent | fixed cost | peak MB above start | growth |")
        print("|---|---|---|---|---|---|---|---|")
        print("\n".join(SUMMARY))
        processes_rows(base, tmp, args.ddp_steps, args.timeout, not args.no_ddp, not args.no_ray, args.rounds)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\nbench_scaling took {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
