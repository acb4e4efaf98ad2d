"""Where one training step goes: data loading, image encoder, pooling, BEV encoder, loss, optimiser.

The step is the one ``vrkit run`` trains: the recipe's source train stage (or, with
``--experiment extrinsic_aug``, the extrinsic-augmentation one), built by
``vrkit.runner.stages.training_setup`` (same dataset, loader, model and loss), on frames the
runner prepares (fewer training scenes than the recipe, which changes no per-step cost). Each
part of the LSS step is timed forward and backward on its own: the graph is cut between the
parts, and each part's backward is run from the gradient the next part sent back, so the parts
add up to one step. The same step under Lightning (``trainer.fit``, per-step wall time from a
callback) shows what the framework adds, and the same in float32 against ``trainer.precision:
auto`` (bf16-mixed where the device has native bfloat16), interleaved. With ``--compile`` it also
times ``torch.compile`` of the model: the first (compiling) step, the steady step, and whether
the compile time is paid back within the recipe's step count.

Run: ``.venv/bin/python benchmarks/bench_training_step.py [--recipe recipes/pitch_sweep.yaml]
[--experiment source|extrinsic_aug] [--steps 20] [--rounds 3] [--compile]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from vrkit.recipes import build_plan, load_recipe
from vrkit.runner import execute, stage_folders
from vrkit.runner.stages import StageContext, training_setup

PARTS = ("data", "image encoder", "pooling", "BEV encoder", "loss", "optimiser")


def prepared_setup(recipe_path: str, out: Path, scenes: int, experiment: str = "source"):
    overrides = [f"experiments=[{{kind: {experiment}}}]", "rigs.sweeps=[]", "rigs.targets=[]", f"data.options.scenes.train={scenes}",
                 "outputs.plots=false", "outputs.html=false", "outputs.examples=0", "trainer.enable_progress_bar=false"]
    recipe = load_recipe(recipe_path, overrides)
    plan = build_plan(recipe)
    train = plan.of_kind("train")[0]
    execute(plan.select(list(train.deps)), recipe, out, quiet=True)
    folders = stage_folders(plan, out, recipe)
    work = Path(tempfile.mkdtemp(prefix="vrkit-bench-train-"))  # not in the run folder, which holds vrkit's files only
    ctx = StageContext(recipe=recipe, stage=train, deps={d: folders[d] for d in train.deps}, out=work)
    return recipe, ctx


def _now(sync) -> float:
    sync()
    return time.perf_counter()


def profile_step(setup, batches, steps: int, sync) -> dict[str, list[float]]:
    """Milliseconds per part per step, the graph cut between parts."""
    model, task = setup.model, setup.task
    opt = torch.optim.AdamW(task.parameters(), lr=setup.spec.lr, weight_decay=setup.spec.weight_decay)
    times: dict[str, list[float]] = {p: [] for p in PARTS}
    stream = _cycle(batches)
    for step in range(steps):
        t0 = _now(sync)
        batch = next(stream)
        t1 = _now(sync)
        images, K, E = batch["images"], batch["intrinsics"], batch["extrinsics"]
        with _autocast(setup):
            depth, context = model.lift(images)
        d_in, c_in = depth.detach().requires_grad_(True), context.detach().requires_grad_(True)
        t2 = _now(sync)
        with _autocast(setup):
            bev = model.splat(d_in, c_in, K, E, (images.shape[-1], images.shape[-2]))
        bev_in = bev.detach().requires_grad_(True)
        t3 = _now(sync)
        with _autocast(setup):
            logits = model.bev_encoder(bev_in)
        logits_in = logits.detach().requires_grad_(True)
        t4 = _now(sync)
        target, mask = task._targets(batch)
        with _autocast(setup):
            loss = task._loss(logits_in, target, mask)
        loss.backward()
        t5 = _now(sync)
        logits.backward(logits_in.grad)
        t6 = _now(sync)
        bev.backward(bev_in.grad)
        t7 = _now(sync)
        torch.autograd.backward([depth, context], [d_in.grad, c_in.grad])
        t8 = _now(sync)
        opt.step()
        opt.zero_grad(set_to_none=True)
        t9 = _now(sync)
        if step == 0:
            continue  # warm-up: allocator, pooling plan, first-touch costs
        for part, ms in zip(PARTS, ((t1 - t0), (t2 - t1) + (t8 - t7), (t3 - t2) + (t7 - t6), (t4 - t3) + (t6 - t5), t5 - t4, t9 - t8)):
            times[part].append(ms * 1000)
    return times


def step_clock():
    """A Lightning callback keeping the wall milliseconds of each training step in ``.times``
    (``bench_scaling.py`` times its steps with it too)."""
    import lightning as L

    class Clock(L.Callback):
        def __init__(self):
            self.times: list[float] = []
            self._t = 0.0

        def on_train_batch_start(self, *args):
            self._t = time.perf_counter()

        def on_train_batch_end(self, *args):
            self.times.append((time.perf_counter() - self._t) * 1000)

    return Clock()


def lightning_step(setup, steps: int) -> tuple[list[float], float]:
    """Per-step wall milliseconds of ``trainer.fit`` and the time of the whole fit (seconds)."""
    clock = step_clock()
    options = dict(setup.trainer_options, max_steps=steps, callbacks=[clock], enable_progress_bar=False)
    trainer = L.Trainer(**options)
    start = time.perf_counter()
    trainer.fit(setup.task, train_dataloaders=setup.loader)
    return clock.times[1:], time.perf_counter() - start


def timed_steps(setup, batches, steps: int, model=None) -> list[float]:
    """Wall milliseconds of each whole step (forward, loss, backward, optimiser), data loading outside."""
    model = model or setup.model
    task = setup.task
    opt = torch.optim.AdamW(model.parameters(), lr=setup.spec.lr)
    out = []
    for _, batch in zip(range(steps), _cycle(batches)):
        t = time.perf_counter()
        with _autocast(setup):
            logits = model(batch["images"], batch["intrinsics"], batch["extrinsics"])
            target, mask = task._targets(batch)
            loss = task._loss(logits, target, mask)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        out.append((time.perf_counter() - t) * 1000)
    return out


def eager_steps(setup, batches, steps: int) -> list[float]:
    return timed_steps(setup, batches, steps)[1:]  # the first step pays one-off costs


def compiled_steps(setup, batches, steps: int) -> tuple[float, list[float]]:
    """(first step seconds, steady-step milliseconds) of the ``torch.compile``-d model: the first step compiles."""
    times = timed_steps(setup, batches, steps, model=torch.compile(setup.model))
    return times[0] / 1000, times[1:]


def compare_precisions(ctx, steps: int, rounds: int) -> None:
    """Lightning steps in float32 and in ``trainer.precision: auto``'s choice, interleaved round by round."""
    from vrkit.nn.precision import auto_precision

    options = ctx.recipe.trainer
    auto = auto_precision(options.get("accelerator", "auto"))
    print(f"\nprecision: auto is {auto} on this machine (native bfloat16: {auto != '32-true'})")
    if auto == "32-true":
        return
    medians: dict[str, list[float]] = {"32-true": [], auto: []}
    for _ in range(rounds):
        for precision in medians:
            setup = training_setup(ctx)  # a fresh model each time: the same work in both
            setup.trainer_options["precision"] = precision
            medians[precision].append(statistics.median(lightning_step(setup, steps + 1)[0]))
    ratios = [f / b for f, b in zip(medians["32-true"], medians[auto])]
    for precision, ms in medians.items():
        print(f"  {precision:<11} step {statistics.median(ms):6.1f} ms median of {rounds} rounds [{min(ms):.1f}-{max(ms):.1f}]")
    print(f"  {auto} is {statistics.median(ratios):.2f}x float32 [{min(ratios):.2f}-{max(ratios):.2f} over the rounds]")


def _autocast(setup):
    """What Lightning's precision plugin wraps a forward in: bfloat16 autocast for ``bf16-mixed``."""
    mixed = str(setup.trainer_options.get("precision")) == "bf16-mixed"
    return torch.autocast("cuda" if torch.cuda.is_available() else "cpu", dtype=torch.bfloat16, enabled=mixed)


def _cycle(iterable):
    while True:
        yield from iterable


def _fmt(ms: list[float]) -> str:
    return f"{statistics.median(ms):7.1f} [{min(ms):.1f}-{max(ms):.1f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="recipes/pitch_sweep.yaml")
    parser.add_argument("--experiment", choices=("source", "extrinsic_aug"), default="source",
                        help="which train stage: extrinsic_aug re-rasterises rotated boxes and builds a pooling plan per sample")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--scenes", type=int, default=8, help="training scenes rendered for the benchmark")
    parser.add_argument("--out", default="runs/bench_training_step")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the float32 / auto precision comparison")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--compile-child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    recipe, ctx = prepared_setup(args.recipe, Path(args.out), args.scenes, args.experiment)
    setup = training_setup(ctx)
    if args.compile_child:
        first, steady = compiled_steps(setup, setup.loader, args.steps + 1)
        print(json.dumps({"first_s": first, "steady_ms": steady}))
        return
    if not all(hasattr(setup.model, a) for a in ("lift", "splat", "bev_encoder")):
        raise SystemExit(f"{args.recipe}: the part-by-part profile knows the compact LSS (lift, splat, bev_encoder); got {type(setup.model).__name__}")
    sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
    b, steps = setup.spec.batch_size, recipe.train.max_steps
    size = tuple(setup.dataset[0]["images"].shape[-2:])
    print(f"{args.recipe}: {args.experiment} train stage, batch {b}, images {size[1]}x{size[0]}, {len(setup.dataset)} frames, "
          f"threads {torch.get_num_threads()}, loader workers {setup.spec.num_workers}, "
          f"precision {setup.trainer_options.get('precision')}")
    torch.manual_seed(0)
    parts = profile_step(setup, setup.loader, args.steps + 1, sync)
    total = sum(statistics.median(v) for v in parts.values())
    print(f"\none step, part by part (forward + backward), ms: median [min-max] of {args.steps}")
    for part, ms in parts.items():
        print(f"  {part:<14} {_fmt(ms):>22}  {100 * statistics.median(ms) / total:5.1f}%")
    print(f"  {'sum':<14} {total:7.1f}")
    eager = eager_steps(setup, setup.loader, args.steps + 1)
    light, fit_s = lightning_step(setup, args.steps + 1)
    print(f"\nwhole step (data loading outside): plain loop {_fmt(eager)} ms; under Lightning {_fmt(light)} ms "
          f"({statistics.median(light) / statistics.median(eager):.2f}x the plain loop; fit() of {args.steps + 1} steps took {fit_s:.1f} s)")
    print(f"the recipe's {steps} steps at the Lightning median: {steps * statistics.median(light) / 1000:.0f} s of stepping")
    compare_precisions(ctx, args.steps, args.rounds)
    if args.compile:
        # In a child process: in this torch build the compiled step can die of a signal, which
        # must be reported, not end the benchmark.
        cmd = [sys.executable, __file__, "--recipe", args.recipe, "--experiment", args.experiment, "--steps", str(args.steps), "--scenes", str(args.scenes),
               "--out", args.out, "--compile-child"]
        child = subprocess.run(cmd, capture_output=True, text=True)
        lines = [ln for ln in child.stdout.splitlines() if ln.startswith("{")]
        if child.returncode != 0 or not lines:
            why = f"killed by signal {-child.returncode}" if child.returncode < 0 else f"exit status {child.returncode}"
            last = (child.stderr.strip().splitlines() or [""])[-1][:160]
            print(f"torch.compile: the compiled step failed ({why}{': ' + last if last else ''}); not kept")
            return
        got = json.loads(lines[-1])
        first, steady = got["first_s"], got["steady_ms"]
        saved = statistics.median(eager) - statistics.median(steady)
        payback = first * 1000 / saved if saved > 0 else float("inf")
        verdict = f"paid back after {payback:.0f} steps" if saved > 0 else "never paid back (no faster)"
        print(f"torch.compile: first step {first:.1f} s, then {_fmt(steady)} ms against eager {_fmt(eager)} ms: "
              f"{verdict}; the recipe runs {steps} steps -> {'keep' if payback < steps else 'do not keep'}")

if __name__ == "__main__":
    main()
