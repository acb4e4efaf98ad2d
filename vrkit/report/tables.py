"""Results rows from finished evaluate stages, the gap recovered, and the CSV / JSON / Markdown tables.

One row per evaluate stage::

    experiment, kind, method, fraction, rig, <delta columns in recipe units>, iou, iou/<class>..., gap_recovered

``method`` is the experiment name, with ``@<fraction>`` for nvs experiments. The share of the
source-to-oracle gap a method recovers on a rig is
``(IoU_method - IoU_source) / (IoU_oracle - IoU_source)``, where source and oracle are the
experiments of those kinds on the same rig; it is left empty when either is missing or when the
gap is smaller than :data:`MIN_GAP` (a ratio of two tiny differences means nothing).
"""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any, Mapping, Sequence

from vrkit.recipes.schema import DELTA_NAMES
from vrkit.rig.rig import deltas_to_recipe

__all__ = ["ResultRow", "make_rows", "add_gap", "rows_to_csv", "rows_to_json", "markdown_table", "MIN_GAP", "method_name"]

#: Oracle-minus-source IoU below which the recovered share is not reported.
MIN_GAP = 0.01

ResultRow = dict  # plain dicts: they go straight to CSV and JSON


def method_name(experiment: str, kind: str, fraction: float | None) -> str:
    return f"{experiment}@{fraction:g}" if kind == "nvs" and fraction is not None else experiment


def make_rows(evaluations: Sequence[tuple[Mapping[str, Any], Mapping[str, Any]]], rig_order: Sequence[str]) -> list[ResultRow]:
    """Rows from ``(stage.info, metrics)`` pairs, ordered by experiment then rig.

    ``info`` has ``experiment, kind, rig, deltas`` (code units) and ``fraction``; ``metrics`` has
    ``iou`` and ``iou_per_class``.
    """
    rows = []
    for info, metrics in evaluations:
        deltas = deltas_to_recipe(info.get("deltas") or {})
        row: ResultRow = {
            "experiment": info["experiment"],
            "kind": info["kind"],
            "method": method_name(info["experiment"], info["kind"], info.get("fraction")),
            "fraction": info.get("fraction"),
            "rig": info["rig"],
        }
        for name in DELTA_NAMES:
            row[name] = float(deltas.get(name, 0.0))
        row["iou"] = float(metrics["iou"])
        per_class = metrics.get("iou_per_class") or {}
        if len(per_class) > 1:
            for cls, v in per_class.items():
                row[f"iou/{cls}"] = float(v)
        row["frames"] = int(metrics.get("frames", 0))
        rows.append(row)
    order = {r: i for i, r in enumerate(rig_order)}
    rows.sort(key=lambda r: order.get(r["rig"], len(order)))
    return add_gap(rows)


def add_gap(rows: list[ResultRow]) -> list[ResultRow]:
    """Fill ``gap_recovered`` in place (and return ``rows``)."""
    source = {r["rig"]: r["iou"] for r in rows if r["kind"] == "source"}
    oracle = {r["rig"]: r["iou"] for r in rows if r["kind"] == "oracle"}
    for r in rows:
        s, o = source.get(r["rig"]), oracle.get(r["rig"])
        if s is None or o is None or (o - s) < MIN_GAP:
            r["gap_recovered"] = None
        else:
            r["gap_recovered"] = (r["iou"] - s) / (o - s)
    return rows


def _columns(rows: Sequence[ResultRow]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    return cols


def rows_to_csv(rows: Sequence[ResultRow]) -> str:
    buf = io.StringIO()
    cols = _columns(rows)
    writer = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if r.get(k) is None else (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k])) for k in cols})
    return buf.getvalue()


def rows_to_json(rows: Sequence[ResultRow], meta: Mapping[str, Any]) -> str:
    clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()} for r in rows]
    return json.dumps({**meta, "results": clean}, indent=2)


def markdown_table(rows: Sequence[ResultRow], rig_order: Sequence[str], rig_titles: Mapping[str, str] | None = None) -> str:
    """A Table-1-style table: one line per method, one column per rig; ``IoU (gap%)`` cells."""
    rigs = [r for r in rig_order if any(row["rig"] == r for row in rows)]
    methods: list[str] = []
    for row in rows:
        if row["method"] not in methods:
            methods.append(row["method"])
    kind_order = {"source": 0, "source_star": 1, "extrinsic_aug": 2, "nvs": 3, "oracle": 4}
    kind_of = {row["method"]: row["kind"] for row in rows}
    methods.sort(key=lambda m: kind_order.get(kind_of[m], 9))
    cell = {(row["method"], row["rig"]): row for row in rows}
    titles = rig_titles or {}
    head = "| method | " + " | ".join(titles.get(r, r) for r in rigs) + " |"
    lines = [head, "|" + "---|" * (len(rigs) + 1)]
    for m in methods:
        parts = []
        for r in rigs:
            row = cell.get((m, r))
            if row is None:
                parts.append("")
                continue
            gap = row.get("gap_recovered")
            extra = f" ({100 * gap:.0f}%)" if gap is not None and row["kind"] not in ("source", "oracle") else ""
            parts.append(f"{row['iou']:.3f}{extra}")
        lines.append(f"| {m} | " + " | ".join(parts) + " |")
    return "\n".join(lines)
