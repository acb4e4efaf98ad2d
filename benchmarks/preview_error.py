"""Where a preview's error comes from: the true target views, changed one way at a time towards
the synthesized ones, scored by the same model.

For every preview evaluation of a finished run (first seed) whose target was also measured, on
the target's true test frames (the same frames, by token, as the synthesized ones):

- ``measured``: the true views with the target rig's labels (the measured IoU);
- ``holes``: the true views with the synthesized views' holes, shown as the preview shows them
  (its ``holes``: filled from the nearest valid pixel, or black): what the missing image edges
  cost;
- ``labels``: the true views with the preview's labels, whose visibility filter is the source
  rig's (an object the source camera saw 10% of may be hidden from the target, and back);
- ``holes+labels``: both;
- ``predicted``: the synthesized views with the preview's labels (the preview's own IoU).

``predicted - (holes+labels)`` is then what the synthesis itself (resampling, stretched texture,
disocclusions, a flat-world guess for translations) costs, beyond the holes. Each is scored on
all cells and on the covered cells of the preview.

Run: ``.venv/bin/python benchmarks/preview_error.py recipes/preview.yaml --out runs/preview``
"""

from __future__ import annotations

import argparse
import json

import torch


def score(model, images, K, E, bev, visibility, min_visibility, covered=None, batch=16):
    """Dataset-level IoU (logits > 0) of ``model``, as :func:`vrkit.runner.stages.run_evaluate`."""
    from torchmetrics.classification import BinaryJaccardIndex

    from vrkit.training import IGNORE_INDEX, counted_cells

    metric = BinaryJaccardIndex(ignore_index=IGNORE_INDEX)
    with torch.inference_mode():
        for s in range(0, len(images), batch):
            sl = slice(s, s + batch)
            logits = model(images[sl].float() / 255, K[sl].float(), E[sl].float())
            target = bev[sl].long()
            if min_visibility > 0:
                target = target.masked_fill(~counted_cells(target, visibility[sl].float(), min_visibility), IGNORE_INDEX)
            if covered is not None:
                target = target.masked_fill(~covered[sl][:, None].expand_as(target), IGNORE_INDEX)
            metric.update(torch.sigmoid(logits.float()), target)
    return float(metric.compute())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recipe")
    parser.add_argument("--out", required=True, help="the run folder")
    parser.add_argument("--set", action="append", default=[], help="the run's --set overrides")
    parser.add_argument("--rig", action="append", default=[], help="only these targets (repeatable)")
    args = parser.parse_args()

    from vrkit.data.holes import fill_holes
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.runner import stage_folders
    from vrkit.prepared import load_prepared
    from vrkit.runner.stages import covered_cells, load_model

    recipe = load_recipe(args.recipe, args.set)
    plan = build_plan(recipe)
    folders = stage_folders(plan, args.out, recipe)
    first = recipe.seeds[0]
    rows = []
    for stage in plan.of_kind("evaluate"):
        info = stage.info
        if info.get("kind") != "preview" or info.get("seed") != first or not info.get("measured"):
            continue
        if args.rig and info["rig"] not in args.rig:
            continue
        measured = plan[info["measured"]]
        need = [stage.deps[0], stage.deps[1], measured.deps[1]]
        if any(folders.get(d) is None for d in need):
            continue
        model = load_model(recipe, folders[stage.deps[0]]).eval()
        synth, true = load_prepared(folders[stage.deps[1]]), load_prepared(folders[measured.deps[1]])
        if synth["tokens"] != true["tokens"]:
            raise SystemExit(f"{stage.id}: the synthesized and true frames are not the same moments")
        valid = synth["valid"]
        how = stage.inputs.get("holes", "black")
        holed = fill_holes(true["images"] * valid.to(torch.uint8), valid, how) if valid is not None else true["images"]
        shown = fill_holes(synth["images"], valid, how)
        size = (int(true["images"].shape[-1]), int(true["images"].shape[-2]))
        covered = covered_cells(valid, synth["intrinsics"], synth["extrinsics"], recipe.grid, size)
        mv = recipe.min_visibility
        K, E = true["intrinsics"], true["extrinsics"]
        variants = {
            "measured": (true["images"], K, E, true["bev"], true["visibility"]),
            "holes": (holed, K, E, true["bev"], true["visibility"]),
            "labels": (true["images"], K, E, synth["bev"], synth["visibility"]),
            "holes+labels": (holed, K, E, synth["bev"], synth["visibility"]),
            "predicted": (shown, synth["intrinsics"], synth["extrinsics"], synth["bev"], synth["visibility"]),
        }
        row = {"preview": info["experiment"], "rig": info["rig"], "holes": how,
               "valid_pixels": 1.0 if valid is None else float(valid.float().mean()),
               "covered_cells": float(covered.float().mean())}
        for name, (im, k, e, bev, vis) in variants.items():
            row[name] = score(model, im, k, e, bev, vis, mv)
            row[f"{name} (covered)"] = score(model, im, k, e, bev, vis, mv, covered)
        rows.append(row)
        print(json.dumps(row), flush=True)
    names = ["measured", "holes", "labels", "holes+labels", "predicted"]
    print("\n| preview | target | valid pixels | covered cells | " + " | ".join(names) + " | synthesis (predicted - holes+labels) |")
    print("|---|---|---|---|" + "---|" * (len(names) + 1))
    for r in rows:
        print(f"| {r['preview']} | {r['rig']} | {100 * r['valid_pixels']:.0f}% | {100 * r['covered_cells']:.0f}% | "
              + " | ".join(f"{r[n]:.3f}" for n in names) + f" | {r['predicted'] - r['holes+labels']:+.3f} |")
    print("\nOn covered cells:\n")
    print("| preview | target | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    for r in rows:
        print(f"| {r['preview']} | {r['rig']} | " + " | ".join(f"{r[n + ' (covered)']:.3f}" for n in names) + " |")


if __name__ == "__main__":
    main()
