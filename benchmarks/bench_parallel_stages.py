"""``vrkit run --parallel N`` against one stage at a time: the wall time of a recipe's trainings and evaluations.

    .venv/bin/python benchmarks/bench_parallel_stages.py [--recipe recipes/pitch_sweep.yaml]
        [--steps 100] [--parallel 2] [--rounds 2]

The recipe's prepare stages run first, untimed, into one stage store. Then its train and
evaluate stages (source, extrinsic augmentation and the oracles: the experiments that need no
synthesizer) run once one at a time with every CPU thread (``parallel=1``, the default) and once
in ``--parallel`` workers with an equal share of the threads each. Each timed run trains under a
seed of its own (prepare stages are not seeded, so all runs read the same frames, and no run can
reuse another's trainings), and the two modes take turns round by round, so a busy machine slows
them alike. It prints each run's wall time, the median of each mode and the ratio
sequential / parallel (above 1: parallel is faster).

Time it only while nothing else runs on the machine.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from vrkit.recipes import build_plan, load_recipe
from vrkit.runner import execute

EXPERIMENTS = "[{kind: source}, {kind: extrinsic_aug}, {kind: oracle}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="recipes/pitch_sweep.yaml")
    parser.add_argument("--steps", type=int, default=100, help="training steps per model (the recipe's: 700)")
    parser.add_argument("--parallel", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--targets", default="[pitch-4, pitch+4]", help="the oracles' targets (YAML list)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="vrkit-bench-parallel-") as tmp:
        store = Path(tmp) / "stages"

        def load(seed: int, name: str):
            recipe = load_recipe(args.recipe, [
                f"experiments={EXPERIMENTS}", f"experiments[2].targets={args.targets}",
                f"train.max_steps={args.steps}", f"seeds=[{seed}]", f"outputs.stages={store}",
                f"outputs.dir={Path(tmp) / name}", "outputs.plots=false", "outputs.html=false", "outputs.examples=0",
                "trainer.enable_progress_bar=false"])
            return recipe, build_plan(recipe)

        recipe, plan = load(0, "prepare")
        start = time.perf_counter()
        execute(plan.select(["prepare/*"]), recipe, recipe.outputs.dir, quiet=True)
        timed = [s for s in plan if s.kind in ("train", "evaluate")]
        print(f"{args.recipe}: prepared in {time.perf_counter() - start:.0f} s; timing "
              f"{sum(s.kind == 'train' for s in timed)} trainings of {args.steps} steps and "
              f"{sum(s.kind == 'evaluate' for s in timed)} evaluations per run")

        seconds: dict[int, list[float]] = {1: [], args.parallel: []}
        seed = 1
        for round_ in range(args.rounds):
            modes = (1, args.parallel) if round_ % 2 == 0 else (args.parallel, 1)
            for parallel in modes:
                recipe, plan = load(seed, f"run-{seed}")
                seed += 1
                start = time.perf_counter()
                summary = execute(plan, recipe, recipe.outputs.dir, quiet=True, parallel=parallel)
                seconds[parallel].append(time.perf_counter() - start)
                print(f"  round {round_ + 1}, parallel={parallel}: {seconds[parallel][-1]:.1f} s "
                      f"({len(summary['ran'])} stages run)")

    one, many = statistics.median(seconds[1]), statistics.median(seconds[args.parallel])
    print(f"median: one at a time {one:.1f} s, --parallel {args.parallel} {many:.1f} s; "
          f"ratio one-at-a-time / parallel = {one / many:.2f}x")


if __name__ == "__main__":
    main()
