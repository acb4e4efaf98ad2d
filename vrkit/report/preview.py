"""The preview section of a report: predicted IoU per target, beside the measured IoU where the
data renders the targets, the error with seed intervals, and whether the preview orders the
targets as the truth does.

A preview evaluation (``kind: preview``) scores a model on the source test split re-rendered into
a target rig, twice (see :func:`vrkit.runner.stages.run_preview_evaluate`):

- ``predicted``: on all cells, as the measured IoU is scored;
- ``predicted_covered``: only on the cells whose column the synthesized views show, which leaves
  out what the re-rendered views cannot show (the strip a pitch leaves empty, say).

The measured IoU is the evaluation of the same model on the target's own test frames (the stage
id in the preview stage's ``measured`` label). Per seed, ``error = predicted - measured``; the
mean absolute error and Kendall's tau between predicted and measured over the targets are
computed per seed, then summarised with :func:`vrkit.report.stats.summarize`.

Example:
    >>> kendall_tau([0.1, 0.2, 0.3], [0.2, 0.25, 0.5])
    1.0
    >>> kendall_tau([0.1, 0.2, 0.3], [0.5, 0.25, 0.2])
    -1.0
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

from vrkit.recipes.schema import DELTA_NAMES
from vrkit.report.stats import summarize
from vrkit.report.tables import moved_deltas, plus_minus
from vrkit.rig.rig import deltas_to_recipe

__all__ = ["PREVIEW_KIND", "kendall_tau", "preview_rows", "summarize_previews", "preview_markdown", "preview_series",
           "SCORES"]

PREVIEW_KIND = "preview"

#: The two predictions, as the report names them.
SCORES = {"predicted": "all cells", "predicted_covered": "covered cells"}


def kendall_tau(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Kendall's tau-b between two rankings of the same items (ties counted as neither).

    1 is the same order, -1 the reverse; None with fewer than two items or when either side is
    all ties."""
    if len(a) != len(b):
        raise ValueError(f"expected two sequences of one length, got {len(a)} and {len(b)}")
    concordant = discordant = ties_a = ties_b = 0
    n = len(a)
    for i in range(n):
        for j in range(i + 1, n):
            da, db = a[i] - a[j], b[i] - b[j]
            if da == 0 and db == 0:
                continue
            if da == 0:
                ties_a += 1
            elif db == 0:
                ties_b += 1
            elif (da > 0) == (db > 0):
                concordant += 1
            else:
                discordant += 1
    denom = math.sqrt((concordant + discordant + ties_a) * (concordant + discordant + ties_b))
    return None if denom == 0 else (concordant - discordant) / denom


def preview_rows(evaluations: Sequence[tuple[Any, Mapping[str, Any]]]) -> list[dict]:
    """Per-seed preview rows from ``(stage, metrics)`` pairs of every finished evaluation.

    Each preview stage's ``measured`` and ``source_eval`` labels name the evaluations of the same
    model on the target's own frames and on the source rig; where they are finished, the row has
    the measured IoU, the errors and the changes from the source rig.
    """
    by_id = {stage.id: metrics for stage, metrics in evaluations}
    rows = []
    for stage, metrics in evaluations:
        info = stage.info
        if info.get("kind") != PREVIEW_KIND:
            continue
        measured = by_id.get(info.get("measured")) if info.get("measured") else None
        source = by_id.get(info.get("source_eval")) if info.get("source_eval") else None
        row: dict[str, Any] = {"row": "preview", "seed": int(info.get("seed", 0)), "experiment": info["experiment"],
                               "synthesizer": info.get("synthesizer"), "model": info.get("model_experiment"),
                               "rig": info["rig"]}
        deltas = deltas_to_recipe(info.get("deltas") or {})
        for name in DELTA_NAMES:
            row[name] = float(deltas.get(name, 0.0))
        row["predicted"] = float(metrics["iou"])
        row["predicted_covered"] = None if metrics.get("iou_covered") is None else float(metrics["iou_covered"])
        row["holes"] = metrics.get("holes", "black")  # evaluations from before the fill showed them black
        row["covered_cells"] = metrics.get("covered_cells")
        row["uncovered_labelled"] = metrics.get("uncovered_labelled")
        row["measured"] = None if measured is None else float(measured["iou"])
        row["source_iou"] = None if source is None else float(source["iou"])
        for score in SCORES:
            suffix = score[len("predicted"):]
            p = row[score]
            row[f"error{suffix}"] = None if p is None or row["measured"] is None else p - row["measured"]
            row[f"predicted_change{suffix}"] = None if p is None or row["source_iou"] is None else p - row["source_iou"]
        row["measured_change"] = None if row["measured"] is None or row["source_iou"] is None else row["measured"] - row["source_iou"]
        row["frames"] = int(metrics.get("frames", 0))
        row["key"] = stage.key
        rows.append(row)
    return rows


_SUMMARISED = ("predicted", "predicted_covered", "measured", "error", "error_covered", "source_iou",
               "predicted_change", "predicted_change_covered", "measured_change", "covered_cells", "uncovered_labelled")


def summarize_previews(rows: Sequence[Mapping[str, Any]], target_order: Sequence[str]) -> dict[str, Any]:
    """``{"cells": [...], "overall": [...]}``: per (preview, target) the mean and 95% interval over
    seeds of every prediction, the measured IoU and the errors; per preview, over the targets
    measured on every seed, the mean absolute error and Kendall's tau (per seed, then summarised)
    and how many seeds order the targets exactly as the truth does."""
    order = {t: i for i, t in enumerate(target_order)}
    cells: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in rows:
        cells.setdefault((r["experiment"], r["rig"]), []).append(r)
    out_cells = []
    for (exp, rig), cell in sorted(cells.items(), key=lambda kv: (kv[0][0], order.get(kv[0][1], len(order)))):
        first = cell[0]
        row: dict[str, Any] = {"row": "preview_summary", "experiment": exp, "synthesizer": first["synthesizer"],
                               "model": first["model"], "rig": rig, "holes": first.get("holes"),
                               **{d: first[d] for d in DELTA_NAMES},
                               "seeds": " ".join(str(r["seed"]) for r in sorted(cell, key=lambda r: r["seed"]))}
        for name in _SUMMARISED:
            values = [r.get(name) for r in cell]
            s = summarize([v for v in values if v is not None]) if all(v is not None for v in values) else summarize([])
            row[name], row[f"{name}_half"] = s["mean"], s["half_width"]
        out_cells.append(row)

    overall = []
    for exp in dict.fromkeys(r["experiment"] for r in rows):
        mine = [r for r in rows if r["experiment"] == exp]
        seeds = sorted({r["seed"] for r in mine})
        # Targets measured on every seed: each seed's summary then covers the same targets.
        targets = [t for t in dict.fromkeys(r["rig"] for r in mine)
                   if all(any(r["rig"] == t and r["seed"] == s and r["measured"] is not None for r in mine) for s in seeds)]
        entry: dict[str, Any] = {"experiment": exp, "synthesizer": mine[0]["synthesizer"], "model": mine[0]["model"],
                                 "targets": targets, "seeds": seeds}
        for score in SCORES:
            suffix = score[len("predicted"):]
            mae, tau, exact = [], [], 0
            for s in seeds:
                by_rig = {r["rig"]: r for r in mine if r["seed"] == s}
                pairs = [(by_rig[t][score], by_rig[t]["measured"]) for t in targets if by_rig[t][score] is not None]
                if len(pairs) != len(targets) or not pairs:
                    continue
                mae.append(math.fsum(abs(p - m) for p, m in pairs) / len(pairs))
                t = kendall_tau([p for p, _ in pairs], [m for _, m in pairs])
                if t is not None:
                    tau.append(t)
                    exact += t == 1.0
            m, k = summarize(mae), summarize(tau)
            entry[f"mae{suffix}"], entry[f"mae{suffix}_half"], entry[f"mae{suffix}_per_seed"] = m["mean"], m["half_width"], mae
            entry[f"tau{suffix}"], entry[f"tau{suffix}_half"], entry[f"tau{suffix}_per_seed"] = k["mean"], k["half_width"], tau
            entry[f"exact_order{suffix}"] = exact
        overall.append(entry)
    return {"cells": out_cells, "overall": overall}


def _pm(row: Mapping[str, Any], name: str, signed: bool = False) -> str:
    mean, half = row.get(name), row.get(f"{name}_half")
    if mean is None:
        return ""
    text = plus_minus(mean, half)
    return ("+" + text) if signed and mean >= 0 else text


def _holes_sentence(cells: Sequence[Mapping[str, Any]]) -> str:
    how = {c["experiment"]: c.get("holes") or "black" for c in cells}
    said = {"nearest": "filled from their nearest shown pixel", "black": "black, as synthesized"}
    if len(set(how.values())) == 1:
        (only,) = set(how.values())
        return f"The model sees the holes {said.get(only, only)}."
    return "The model sees the holes " + "; ".join(f"{said.get(h, h)} in {e}" for e, h in how.items()) + "."


def preview_markdown(study: Mapping[str, Any], seeds: Sequence[int]) -> list[str]:
    """The report's preview section, as Markdown lines (empty without previews)."""
    cells, overall = study["cells"], study["overall"]
    if not cells:
        return []
    several = len(seeds) > 1
    spread = (f" Mean over {len(seeds)} seeds ± the half-width of the 95% Student-t interval; the error is computed "
              "per seed, then summarised." if several else " One seed: no interval.")
    lines = ["## Preview: predicted against measured IoU", "",
             "Each preview evaluates a model on the source rig's test split re-rendered into a target rig by a view "
             "synthesizer, with its labels unchanged: a prediction made from source-rig data alone. "
             "*Predicted (all cells)* scores every cell, as the measured IoU does; *predicted (covered cells)* leaves out "
             "the cells whose column (the ground and a car's height above it) falls into a hole of the synthesized views. "
             "*Measured* is the same model on the target rig's own test frames, where the data can render them; "
             "*error* is predicted minus measured; *covered* is the share of cells the synthesized views cover. "
             + _holes_sentence(cells) + spread, ""]
    table = ["| preview | model | target | source rig | predicted (all cells) | predicted (covered cells) | covered | measured "
             "| error (all cells) | error (covered cells) | predicted change (all cells) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in cells:
        covered = "" if c.get("covered_cells") is None else f"{100 * c['covered_cells']:.0f}%"
        table.append(f"| {c['experiment']} | {c['model']} | {c['rig']} | {_pm(c, 'source_iou')} | {_pm(c, 'predicted')} "
                     f"| {_pm(c, 'predicted_covered')} | {covered} | {_pm(c, 'measured')} | {_pm(c, 'error', True)} "
                     f"| {_pm(c, 'error_covered', True)} | {_pm(c, 'predicted_change', True)} |")
    lines += ["\n".join(table), ""]
    measured = [o for o in overall if o["targets"]]
    if measured:
        lines += ["Over the targets measured on every seed: mean absolute error of the prediction, Kendall's tau between "
                  "predicted and measured IoU over the targets (1: the same order), and the seeds whose prediction orders "
                  "the targets exactly as the truth.", ""]
        table = ["| preview | targets | MAE (all cells) | MAE (covered cells) | Kendall's tau (all cells) "
                 "| Kendall's tau (covered cells) | exact order (all / covered) |",
                 "|---|---|---|---|---|---|---|"]
        for o in measured:
            n = len(o["seeds"])
            table.append(f"| {o['experiment']} | {len(o['targets'])} | {_pm(o, 'mae')} | {_pm(o, 'mae_covered')} "
                         f"| {_pm(o, 'tau')} | {_pm(o, 'tau_covered')} | {o['exact_order']}/{n} / {o['exact_order_covered']}/{n} |")
        lines += ["\n".join(table), ""]
    return lines


def preview_series(cells: Sequence[Mapping[str, Any]], delta: str) -> dict[str, list[tuple[float, ...]]]:
    """``{line: [(delta value, iou[, half-width])]}`` for the preview plot against ``delta``:
    per preview its predictions on all and on covered cells, and per model the measured IoU; the
    source rig's IoU is every line's point at 0."""
    series: dict[str, list[tuple[float, ...]]] = {}

    def add(name: str, x: float, c: Mapping[str, Any], field: str) -> None:
        if c.get(field) is None:
            return
        pts = series.setdefault(name, [])
        if any(p[0] == x for p in pts):
            return
        half = c.get(f"{field}_half")
        pts.append((x, c[field]) if half is None else (x, c[field], half))

    for c in cells:
        if delta not in moved_deltas(c):
            continue
        x = c[delta]
        add(f"{c['experiment']}: predicted (all cells)", x, c, "predicted")
        add(f"{c['experiment']}: predicted (covered cells)", x, c, "predicted_covered")
        add(f"{c['model']}: measured", x, c, "measured")
        for name in (f"{c['experiment']}: predicted (all cells)", f"{c['experiment']}: predicted (covered cells)",
                     f"{c['model']}: measured"):
            if name in series:
                add(name, 0.0, c, "source_iou")
    return {k: v for k, v in series.items() if len(v) > 1}
