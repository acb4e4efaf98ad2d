"""How well the truth itself orders a group of targets: the measured IoUs under resampled test frames.

A preview that orders the targets "exactly as the truth" must resolve the smallest gap between
two targets' measured IoUs. That gap is itself measured on a finite test split: resampling its
frames (the same frames for every target: they are the same moments seen by each rig) shows how
often the measured order stays as it is. This reads a finished run, recomputes per frame the
intersection and union of each measured evaluation in the group and of its preview, and gives
per seed and preview:

- the pairs of targets the preview orders otherwise than the truth, with both gaps and how often
  the truth's own order of the pair survives a bootstrap of the test frames;
- how often the truth's order of the whole group survives, and how often the preview's order
  equals the resampled truth's.

Run: ``.venv/bin/python benchmarks/preview_order.py recipes/preview_study.yaml --out runs/preview_study
--targets pitch-8,pitch-4,pitch-2,pitch-1,pitch+1,pitch+2,pitch+4,pitch+8``
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
import torch


def per_frame_counts(model, images, K, E, bev, visibility, min_visibility, batch=16) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the intersection and union (cells, every class) of ``model``'s prediction, as
    the evaluation counts them (logits > 0; cells below the visibility filter left out)."""
    from vrkit.training import IGNORE_INDEX, counted_cells

    inter, union = [], []
    with torch.inference_mode():
        for s in range(0, len(images), batch):
            sl = slice(s, s + batch)
            pred = model(images[sl].float() / 255, K[sl].float(), E[sl].float()) > 0
            target = bev[sl].long()
            if min_visibility > 0:
                target = target.masked_fill(~counted_cells(target, visibility[sl].float(), min_visibility), IGNORE_INDEX)
            counted = target != IGNORE_INDEX
            hit = target == 1
            inter.append(((pred & hit) & counted).flatten(1).sum(1))
            union.append(((pred | hit) & counted).flatten(1).sum(1))
    return torch.cat(inter).double().numpy(), torch.cat(union).double().numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recipe")
    parser.add_argument("--out", required=True, help="the run folder")
    parser.add_argument("--targets", required=True, help="the group, comma-separated")
    parser.add_argument("--set", action="append", default=[], help="the run's --set overrides")
    parser.add_argument("--resamples", type=int, default=2000)
    args = parser.parse_args()

    from preview_error import measured_previews  # this folder's script: its finished-preview walk

    from vrkit.data.holes import fill_holes

    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    found: dict[tuple[str, int], dict[str, tuple]] = {}
    for recipe, stage, model, synth, true in measured_previews(args.recipe, args.set, args.out, targets):
        info, mv = stage.info, recipe.min_visibility
        shown = fill_holes(synth["images"], synth["valid"], stage.inputs.get("holes", "black"))
        found.setdefault((info["experiment"], info["seed"]), {})[info["rig"]] = (
            per_frame_counts(model, true["images"], true["intrinsics"], true["extrinsics"], true["bev"], true["visibility"], mv),
            per_frame_counts(model, shown, synth["intrinsics"], synth["extrinsics"], synth["bev"], synth["visibility"], mv),
        )
    rng = np.random.default_rng(0)
    for (exp, seed), by_rig in sorted(found.items()):
        if set(by_rig) != set(targets):
            continue
        n = len(next(iter(by_rig.values()))[0][0])
        picks = rng.integers(0, n, size=(args.resamples, n))

        def iou(counts, rows=None):
            i, u = counts
            return i.sum() / u.sum() if rows is None else i[rows].sum(1) / u[rows].sum(1)

        truth = np.array([iou(by_rig[t][0]) for t in targets])
        pred = np.array([iou(by_rig[t][1]) for t in targets])
        boot = np.stack([iou(by_rig[t][0], picks) for t in targets], 1)  # [resamples, targets]
        boot_pred = np.stack([iou(by_rig[t][1], picks) for t in targets], 1)
        same_order = (np.argsort(boot, 1) == np.argsort(truth)).all(1).mean()
        preview_right = (np.argsort(boot, 1) == np.argsort(boot_pred, 1)).all(1).mean()
        print(f"\n{exp}, seed {seed}, {n} frames: the truth's order of the {len(targets)} targets survives "
              f"{100 * same_order:.1f}% of {args.resamples} frame resamples; the preview orders them as the resampled "
              f"truth in {100 * preview_right:.1f}%")
        for a, b in itertools.combinations(range(len(targets)), 2):
            gap, pgap = truth[a] - truth[b], pred[a] - pred[b]
            if gap * pgap < 0:
                keeps = (np.sign(boot[:, a] - boot[:, b]) == np.sign(gap)).mean()
                print(f"  {targets[a]} vs {targets[b]}: measured gap {gap:+.4f}, predicted {pgap:+.4f}; "
                      f"the measured order of the pair holds in {100 * keeps:.0f}% of resamples")


if __name__ == "__main__":
    main()
