"""Where a preview's error comes from: the true target views, changed one way at a time towards
the synthesized ones, scored by the same model.

For every preview evaluation of a finished run whose target was also measured, on the target's
true test frames (the same frames, by token, as the synthesized ones), IoU on all cells:

- ``measured``: the true views with the target rig's labels (the measured IoU);
- ``labels``: the true views with the preview's labels, whose visibility filter is the source
  rig's (an object the source camera saw 10% of may be hidden from the target, and back);
- ``holes black`` / ``holes filled``: the true views, preview labels, with the synthesized
  views' holes blacked out, or filled from their nearest valid pixel (``holes: nearest``, what a
  preview shows the model by default): what the missing image edges cost, either way;
- ``predicted black`` / ``predicted filled``: the synthesized views, preview labels, with the
  holes black or filled: the preview's own IoU under ``holes: black`` and ``holes: nearest``.

``predicted filled - holes filled`` is then what the synthesis itself (resampling, stretched
texture, disocclusions, a flat-world guess for translations) costs, beyond the holes. Rows are
per seed; the last table averages the seeds.

Run: ``.venv/bin/python benchmarks/preview_error.py recipes/preview.yaml --out runs/preview``
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import torch

VARIANTS = ("measured", "labels", "holes black", "holes filled", "predicted black", "predicted filled")


def score(model, images, K, E, bev, visibility, min_visibility, batch=16):
    """Dataset-level IoU (logits > 0) of ``model``, as :func:`vrkit.runner.stages.score_model`."""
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
            metric.update(torch.sigmoid(logits.float()), target)
    return float(metric.compute())


def measured_previews(recipe_path: str, overrides: list[str], out: str, rigs: list[str] | None = None):
    """``(recipe, stage, model, synthesized, true)`` for every finished preview evaluation of the
    run in ``out`` whose target was also measured (optionally only the targets ``rigs``): the
    model, the synthesized frames and the target's true frames, the same moments by token."""
    from vrkit.prepared import load_prepared
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.runner import stage_folders
    from vrkit.runner.stages import load_model

    recipe = load_recipe(recipe_path, overrides)
    plan = build_plan(recipe)
    folders = stage_folders(plan, out, recipe)
    for stage in plan.of_kind("evaluate"):
        info = stage.info
        if info.get("kind") != "preview" or not info.get("measured") or (rigs and info["rig"] not in rigs):
            continue
        measured = plan[info["measured"]]
        if any(folders.get(d) is None for d in (stage.deps[0], stage.deps[1], measured.deps[1])):
            continue
        model = load_model(recipe, folders[stage.deps[0]]).eval()
        synth, true = load_prepared(folders[stage.deps[1]]), load_prepared(folders[measured.deps[1]])
        if synth["tokens"] != true["tokens"]:
            raise SystemExit(f"{stage.id}: the synthesized and true frames are not the same moments")
        yield recipe, stage, model, synth, true


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recipe")
    parser.add_argument("--out", required=True, help="the run folder")
    parser.add_argument("--set", action="append", default=[], help="the run's --set overrides")
    parser.add_argument("--rig", action="append", default=[], help="only these targets (repeatable)")
    args = parser.parse_args()

    from vrkit.data.holes import fill_holes

    rows = []
    for recipe, stage, model, synth, true in measured_previews(args.recipe, args.set, args.out, args.rig):
        info = stage.info
        valid = synth["valid"]
        black = true["images"] if valid is None else true["images"] * valid.to(torch.uint8)
        mv = recipe.min_visibility
        K, E, Ks, Es = true["intrinsics"], true["extrinsics"], synth["intrinsics"], synth["extrinsics"]
        own, preview = (true["bev"], true["visibility"]), (synth["bev"], synth["visibility"])
        variants = {
            "measured": (true["images"], K, E, *own),
            "labels": (true["images"], K, E, *preview),
            "holes black": (black, K, E, *preview),
            "holes filled": (fill_holes(black, valid), K, E, *preview),
            "predicted black": (synth["images"], Ks, Es, *preview),
            "predicted filled": (fill_holes(synth["images"], valid), Ks, Es, *preview),
        }
        row = {"preview": info["experiment"], "rig": info["rig"], "seed": info["seed"],
               "valid_pixels": 1.0 if valid is None else float(valid.float().mean())}
        for name, (im, k, e, bev, vis) in variants.items():
            row[name] = score(model, im, k, e, bev, vis, mv)
        rows.append(row)
        print(json.dumps(row), flush=True)

    def table(rows, title):
        print(f"\n{title}\n")
        print("| preview | target | seeds | valid pixels | " + " | ".join(VARIANTS)
              + " | error black | error filled | synthesis (predicted filled - holes filled) |")
        print("|---|---|---|---|" + "---|" * (len(VARIANTS) + 3))
        for r in rows:
            print(f"| {r['preview']} | {r['rig']} | {r['seed']} | {100 * r['valid_pixels']:.0f}% | "
                  + " | ".join(f"{r[n]:.3f}" for n in VARIANTS)
                  + f" | {r['predicted black'] - r['measured']:+.3f} | {r['predicted filled'] - r['measured']:+.3f}"
                  + f" | {r['predicted filled'] - r['holes filled']:+.3f} |")

    table(rows, "Per seed:")
    by_cell: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        by_cell[(r["preview"], r["rig"])].append(r)
    means = []
    for (exp, rig), cell in by_cell.items():
        mean = {k: sum(r[k] for r in cell) / len(cell) for k in ("valid_pixels", *VARIANTS)}
        means.append({"preview": exp, "rig": rig, "seed": " ".join(str(r["seed"]) for r in cell), **mean})
    table(means, "Mean over seeds (the errors are of the means, which equal the means of the errors):")
    for exp in dict.fromkeys(r["preview"] for r in rows):
        mine = [r for r in rows if r["preview"] == exp]
        for which in ("black", "filled"):
            mae = sum(abs(r[f"predicted {which}"] - r["measured"]) for r in mine) / len(mine)
            print(f"{exp}: mean absolute error, holes {which}, over {len(mine)} (target, seed) pairs: {mae:.4f}")


if __name__ == "__main__":
    main()
