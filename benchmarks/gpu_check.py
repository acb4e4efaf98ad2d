"""The GPU check (``make gpu-check``): does vrkit run on this CUDA machine, and how fast? One table.

    .venv/bin/python benchmarks/gpu_check.py [--steps 5] [--timeout 90] [--only recipes,reference,ddp]
        [--nuscenes ROOT] [--carla ROOT] [--drivesim ROOT] [--checkpoint FILE]

Without CUDA it says so in one line and exits 0. With CUDA it checks, in about 5 minutes on one
GPU, and prints one Markdown table (paste it into docs/scaling.md):

- every ``recipes/paper/*.yaml`` (``base.yaml`` is the settings they include, not a recipe) run by
  ``vrkit run`` on one GPU for ``--steps`` training steps (``--set train.max_steps=N``; the
  Worldsheet fit too) with tiny data (one scene of four frames per split, one town block, batch
  4) and the recipe's own image size, model and precision, on its source rig and its first target
  only (``--only`` the evaluations of those two rigs, ``--with-deps``; the trainer block set to
  ``devices=1``, ``strategy=auto``). A recipe whose data root (or checkpoint) is not given (the
  nuScenes, CARLA and DRIVE Sim ones, unless ``--nuscenes``, ``--carla``, ``--drivesim``,
  ``--checkpoint`` name them) gets a row saying what it needs instead of a run;
- the reference LSS (128x352) and CVT (224x480) train steps at batch 4 x 6 cameras on CUDA in
  float32, as ``benchmarks/bench_reference_models.py`` builds them (forward, the preset's loss,
  backward, clipping, the preset's optimiser): median step time and ``torch.cuda.max_memory_allocated``
  beside the official codes' figures in docs/reference_models.md (measured there on 2 CPU
  threads: the only official figures vrkit has; the GPU column is new);
- DDP with two processes: ``recipes/smoke.yaml``'s ``train/source`` with ``trainer.strategy=ddp``
  on two GPUs (NCCL) when there are two; on one GPU, DDP on that GPU (one process, NCCL) and a
  row of two CPU processes (gloo) instead, each row saying which it is.

A row that fails says so with the last line of its output and the check goes on; the exit status
is 1 when any row that could run failed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

#: Data a recipe's adapter needs, by the recipe key that names it: the flag that supplies it.
NEEDS = {"data.options.root": {"nuscenes": "nuscenes", "vrbench": "carla"}, "data.test.options.root": {"vrbench": "drivesim"}}
TINY = ["data.options.scenes={train: 1, val: 1, test: 1}", "data.options.frames_per_scene=4", "data.options.blocks=1",
        "train.batch_size=4", "train.num_workers=2", "trainer.enable_progress_bar=false", "outputs.plots=false", "outputs.html=false", "outputs.examples=0"]


def no_cuda_line() -> str | None:
    import torch

    if torch.cuda.is_available():
        return None
    built = torch.version.cuda or "no"
    return f"gpu-check: no CUDA device here (torch {torch.__version__}, CUDA build: {built}); nothing to check"


def vrkit_cmd() -> list[str]:
    from bench_scaling import vrkit_cmd as cmd

    return cmd()


def run(cmd: list[str], timeout: float) -> tuple[int | None, float, str]:
    """``(exit status or None on timeout, wall seconds, last output line)`` of ``cmd`` in its own session."""
    from bench_scaling import run_child

    code, wall, _, tail = run_child(cmd, timeout)
    return code, wall, (tail.splitlines() or [""])[-1][:160]


# -- recipes -----------------------------------------------------------------------------------------


def recipe_row(path: Path, args, tmp: Path) -> list[str]:
    from vrkit.errors import VrkitError
    from vrkit.recipes import build_plan, load_recipe

    base = ["trainer.devices=1", "trainer.strategy=auto"] + (["trainer.accelerator=cpu", "trainer.precision=32-true"] if args.cpu else [])
    sets = base + TINY + [f"train.max_steps={args.steps}", f"outputs.dir={tmp / path.stem}"]
    given = {"nuscenes": args.nuscenes, "carla": args.carla, "drivesim": args.drivesim}
    missing = []
    if args.checkpoint:
        sets.append(f"model.checkpoint={args.checkpoint}")
    try:
        raw = load_recipe(str(path), base + ([f"model.checkpoint={args.checkpoint}"] if args.checkpoint else []))
    except VrkitError as err:
        if "model.checkpoint" not in str(err) or args.checkpoint:
            return [path.name, "recipe refused", "-", "-", str(err).splitlines()[0][:160]]
        # Read what else it needs with the evaluation-only experiment given steps (never run so).
        missing.append("model.checkpoint (--checkpoint FILE, an official LSS model525000.pt)")
        raw = load_recipe(str(path), base + ["experiments[0].train.max_steps=1"])
    data = raw.config.get("data", {})
    for key, section in (("data.options.root", data), ("data.test.options.root", data.get("test") or {})):
        adapter = section.get("adapter")
        if section and (section.get("options") or {}).get("root") is None and adapter in NEEDS[key]:
            flag = NEEDS[key][adapter]
            if given[flag]:
                sets.append(f"{key}={given[flag]}")
            else:
                missing.append(f"{key} ({adapter}: --{flag} ROOT)")
    if missing:
        return [path.name, "needs data", "-", "-", "not run, not on this machine: " + ", ".join(missing)]
    for key, ref in (raw.config.get("synthesizers") or {}).items():
        if ref.get("name") == "worldsheet":
            sets.append(f"synthesizers.{key}.options.max_steps={args.steps}")
    try:
        recipe = load_recipe(str(path), sets)
        plan = build_plan(recipe)
    except VrkitError as err:
        return [path.name, "recipe refused", "-", "-", str(err).splitlines()[0][:160]]
    rigs = {"source"} | ({recipe.targets[0].name} if recipe.targets else set())
    val, test = getattr(recipe.data, "val_split", None), recipe.data.test_split
    first_fraction: dict[str, object] = {}
    chosen = []
    for s in plan.of_kind("evaluate"):
        if s.info.get("rig") not in rigs or (s.info.get("split") == val and val != test):
            continue
        exp = s.info.get("experiment")
        if first_fraction.setdefault(exp, s.info.get("fraction")) != s.info.get("fraction"):
            continue  # one NVS fraction per experiment
        chosen.append(s.id)
    cmd = vrkit_cmd() + ["run", str(path)]
    for s in sets:
        cmd += ["--set", s]
    for sid in chosen:
        cmd += ["--only", sid]
    cmd.append("--with-deps")
    if args.dry_run:
        return [path.name, "dry run", "-", f"{len(chosen)} evaluations", " ".join(cmd[1:])]
    code, wall, last = run(cmd, args.timeout)
    trains = _train_summaries(recipe, plan)
    speed = ", ".join(f"{sid.split('/', 1)[1]}: {v['steps']} steps in {v['seconds']:.1f} s" for sid, v in trains[:2])
    what = f"{recipe.model.name} {recipe.trainer.get('precision')}" + (f"; {speed}" if speed else "")
    if code == 0:
        return [path.name, "ok", f"{wall:.0f} s", f"{len(chosen)} evaluations", what]
    state = "timed out" if code is None else f"failed (exit {code})"
    return [path.name, state, f"{wall:.0f} s", f"{len(chosen)} evaluations", last]


def _train_summaries(recipe, plan) -> list[tuple[str, dict]]:
    from vrkit.runner import stage_folders

    out = []
    for sid, folder in stage_folders(plan, recipe.outputs.dir, recipe).items():
        if folder is not None and sid.startswith("train/"):
            try:
                summary = json.loads((folder / "done.json").read_text())["summary"]
                if summary.get("steps"):
                    out.append((sid, summary))
            except (OSError, ValueError, KeyError):
                continue
    return sorted(out, key=lambda item: (item[0] != "train/source", item[0]))


# -- the reference models ----------------------------------------------------------------------------


def reference_rows(repeats: int) -> list[list[str]]:
    import torch

    import bench_reference_models as ref
    from vrkit.training.losses import bev_loss

    rows = []
    for name in ("lss-4x6", "cvt-4x6"):
        kind, batch, cameras = ref.CONFIGS[name]
        try:
            model, (images, K, E), target = ref._setup(kind, batch, cameras)
            dev = torch.device("cuda")
            model.to(dev).train()
            images, K, E, target = images.to(dev), K.to(dev), E.to(dev), target.to(dev)
            preset = type(model).training_preset({"variant": "reference"})
            opt_cls = torch.optim.Adam if preset["train.optimizer"] == "adam" else torch.optim.AdamW
            opt = opt_cls(model.parameters(), lr=preset["train.lr"], weight_decay=preset["train.weight_decay"])

            def step():
                opt.zero_grad(set_to_none=True)
                loss = bev_loss(model(images, K, E), target, None, preset["train.loss"], 2.13, 2.0, None)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), preset["train.gradient_clip_val"])
                opt.step()
                torch.cuda.synchronize()

            step()  # warm-up: cuDNN's algorithm choice, the pooling plan, the allocator
            torch.cuda.reset_peak_memory_stats()
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                step()
                times.append(time.perf_counter() - t)
            peak = torch.cuda.max_memory_allocated() / 2**30
            official_s, official_gb = ref.OFFICIAL[name]
            rows.append([f"reference {kind.upper()} {batch}x{cameras}", "ok", f"{statistics.median(times) * 1e3:.0f} ms/step",
                         f"{peak:.2f} GiB max allocated",
                         f"float32, median of {repeats}; official code on 2 CPU threads: {official_s} s/step, {official_gb} GB RSS "
                         f"(docs/reference_models.md); vrkit on 2 CPU threads: see there"])
            del model, opt, images, K, E, target
            torch.cuda.empty_cache()
        except Exception as err:  # noqa: BLE001 - one row per check, the others go on
            rows.append([f"reference {kind.upper()} {batch}x{cameras}", "failed", "-", "-", f"{type(err).__name__}: {str(err)[:140]}"])
    return rows


# -- DDP --------------------------------------------------------------------------------------------


def ddp_rows(args, tmp: Path) -> list[list[str]]:
    import torch

    from bench_scaling import ddp_available

    why = ddp_available()
    if why is not None:
        return [["DDP", "not available", "-", "-", why]]
    gpus = torch.cuda.device_count()
    runs = []
    if gpus >= 2:
        runs.append(("DDP 2 GPUs (NCCL)", ["trainer.accelerator=gpu", "trainer.devices=2", "trainer.strategy=ddp"]))
    else:
        runs.append(("DDP 1 GPU (NCCL, one process; this machine has one GPU)", ["trainer.accelerator=gpu", "trainer.devices=1", "trainer.strategy=ddp"]))
        runs.append(("DDP 2 CPU processes (gloo fallback: one GPU here)", ["trainer.accelerator=cpu", "trainer.devices=2", "trainer.strategy=ddp"]))
    rows = []
    for label, extra in runs:
        out = tmp / f"ddp-{len(rows)}"
        cmd = vrkit_cmd() + ["run", str(ROOT / "recipes" / "smoke.yaml"), "--only", "train/source", "--with-deps"]
        for s in extra + [f"train.max_steps={max(args.steps, 4)}", f"outputs.dir={out}", "trainer.enable_progress_bar=false"]:
            cmd += ["--set", s]
        code, wall, last = run(cmd, args.timeout)
        if code != 0:
            rows.append([label, "timed out" if code is None else f"failed (exit {code})", f"{wall:.0f} s", "-", last])
            continue
        summary = next((json.loads(p.read_text()).get("summary", {}) for p in (out / "stages" / "train").glob("*/done.json")), {})
        rows.append([label, "ok", f"{wall:.0f} s", "-", f"train/source: {summary.get('steps')} steps in {summary.get('seconds')} s, "
                     f"{summary.get('processes', 1)} process(es)"])
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="training (and Worldsheet fit) steps per recipe")
    parser.add_argument("--timeout", type=float, default=90, help="seconds per vrkit run before it is stopped")
    parser.add_argument("--repeats", type=int, default=5, help="timed reference train steps")
    parser.add_argument("--only", default="recipes,reference,ddp")
    parser.add_argument("--recipes", default="*.yaml", help="which recipes/paper files (a glob)")
    parser.add_argument("--nuscenes", help="a nuScenes-format root for the nuScenes recipes")
    parser.add_argument("--carla", help="the paper's CARLA release root (carla_sweeps.yaml)")
    parser.add_argument("--drivesim", help="the paper's DRIVE Sim release root (drivesim_table1.yaml)")
    parser.add_argument("--checkpoint", help="an official LSS checkpoint (official_checkpoint.yaml)")
    # For testing the check itself on a machine without a GPU:
    parser.add_argument("--dry-run", action="store_true", help=argparse.SUPPRESS)  # print the recipe commands only
    parser.add_argument("--cpu", action="store_true", help=argparse.SUPPRESS)  # run the recipe rows on the CPU
    args = parser.parse_args()
    line = no_cuda_line()
    if line is not None and not (args.dry_run or args.cpu):
        print(line)
        return 0
    import torch

    parts = set(args.only.split(","))
    start = time.perf_counter()
    if line is None:
        print(f"gpu-check: {torch.cuda.get_device_name(0)} x {torch.cuda.device_count()}, torch {torch.__version__}, "
              f"CUDA {torch.version.cuda}", flush=True)
    else:
        print(f"gpu-check: {'dry run' if args.dry_run else 'recipe rows on the CPU'} (testing the check; {line.split(': ', 1)[1]})")
        parts &= {"recipes"}
    os.environ.setdefault("VRKIT_CACHE", str(Path(tempfile.gettempdir()) / "vrkit-gpu-check-cache"))
    tmp = Path(tempfile.mkdtemp(prefix="vrkit-gpu-check-"))
    rows: list[list[str]] = []
    try:
        if "recipes" in parts:
            for path in sorted((ROOT / "recipes" / "paper").glob(args.recipes)):
                if path.name == "base.yaml":
                    continue
                rows.append(recipe_row(path, args, tmp))
                print(f"  {path.name}: {rows[-1][1]}", flush=True)
        if "reference" in parts:
            rows += reference_rows(args.repeats)
            print("  reference models: done", flush=True)
        if "ddp" in parts:
            rows += ddp_rows(args, tmp)
            print("  DDP: done", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\n| check | result | time | size / memory | notes |\n|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(c.replace("|", "/") for c in r) + " |")
    print(f"\ngpu-check took {time.perf_counter() - start:.0f} s")
    ran = [r for r in rows if r[1] not in ("needs data", "not available", "dry run")]
    return 1 if any(r[1] != "ok" for r in ran) else 0


if __name__ == "__main__":
    sys.exit(main())
