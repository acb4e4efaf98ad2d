"""Choose a recipe's learning rate and step count on the validation split, never on test data.

For every (learning rate, steps) pair it trains the recipe's source model (``experiments:
[{kind: source}]``, no targets) with each seed and evaluates it on the source rig's
``data.val_split`` (held-out drives of the training towns), through ``vrkit run``'s own stages
(so prepared frames and finished trainings are reused between pairs and between runs). It prints
the validation IoU per pair as mean ± 95% t-interval over the seeds and the pick: the best mean.

Run: ``.venv/bin/python benchmarks/choose_on_val.py [--recipe recipes/pitch_sweep.yaml]
[--lr 1e-3 3e-3 1e-2] [--steps 350 700 1000] [--seeds 0] [--out runs/choose_on_val]``
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

from vrkit.recipes import build_plan, load_recipe
from vrkit.report.stats import summarize
from vrkit.runner import execute, stage_folders


def validation_iou(recipe_path: str, lr: float, steps: int, seeds: list[int], out: Path) -> list[float]:
    """The source model's source-rig IoU on the validation split, one per seed."""
    overrides = [
        "experiments=[{kind: source}]", "rigs.sweeps=[]", "rigs.targets=[]",
        f"train.lr={lr}", f"train.max_steps={steps}", f"seeds={json.dumps(seeds)}",
        "trainer.enable_progress_bar=false", "outputs.plots=false", "outputs.html=false", "outputs.examples=0",
        f"outputs.dir={json.dumps(str(out))}",
    ]
    recipe = load_recipe(recipe_path, overrides)
    if recipe.data.val_split is None:
        raise SystemExit(f"{recipe_path}: data.val_split is not set; the choice needs a validation split")
    # The source experiment evaluates on the test split: point it at the validation split.
    recipe = load_recipe(recipe_path, [*overrides, f"data.test_split={recipe.data.val_split}"])
    plan = build_plan(recipe)
    execute(plan, recipe, out, quiet=True)
    folders = stage_folders(plan, out, recipe)
    ious = []
    for stage in plan.of_kind("evaluate"):
        metrics = json.loads((folders[stage.id] / "metrics.json").read_text())
        ious.append(float(metrics["iou"]))
    return ious


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="recipes/pitch_sweep.yaml")
    parser.add_argument("--lr", type=float, nargs="+", default=[1e-3, 3e-3, 1e-2])
    parser.add_argument("--steps", type=int, nargs="+", default=[700])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--out", default="runs/choose_on_val")
    args = parser.parse_args()
    out = Path(args.out)
    print(f"{args.recipe}: source model, validation split, seeds {args.seeds}")
    print(f"{'lr':>8} {'steps':>6}  validation IoU (mean ± 95% interval)   per seed          time")
    best = None
    for lr, steps in itertools.product(args.lr, args.steps):
        t = time.perf_counter()
        ious = validation_iou(args.recipe, lr, steps, args.seeds, out)
        s = summarize(ious)
        half = f" ± {s['half_width']:.3f}" if s["half_width"] is not None else ""
        print(f"{lr:>8g} {steps:>6d}  {s['mean']:.3f}{half:<28} {' '.join(f'{v:.3f}' for v in ious):<17} "
              f"{time.perf_counter() - t:.0f} s", flush=True)
        if best is None or s["mean"] > best[0]:
            best = (s["mean"], lr, steps)
    print(f"pick: lr {best[1]:g}, {best[2]} steps (validation IoU {best[0]:.3f})")


if __name__ == "__main__":
    main()
