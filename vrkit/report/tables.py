"""Results rows from finished evaluate stages, the gap recovered, summaries over seeds, paired
comparisons, and the CSV / JSON / Markdown tables.

One row per evaluate stage (per seed)::

    row=seed, seed, split, experiment, kind, method, fraction, rig, <delta columns in recipe units>,
    iou, iou/<class>..., frames, key (the evaluate stage's), gap_recovered

and one summary row per cell (method and rig, test split), with the mean over seeds in ``iou``
and ``gap_recovered`` and their spread beside them (:func:`summarize_rows`; the interval is
:data:`vrkit.report.stats.INTERVAL_METHOD`).

``method`` is the experiment name, with ``@<fraction>`` for nvs experiments, and ``@val`` for the
fraction picked per target on the validation split (``data.val_split``; never on test frames).
The share of the source-to-oracle gap a method recovers on a rig is
``(IoU_method - IoU_source) / (IoU_oracle - IoU_source)``, where source and oracle are the
experiments of those kinds on the same rig *and seed*; it is computed per seed and then
summarised, and left empty when either is missing or when the gap is smaller than
:data:`MIN_GAP` (a ratio of two tiny differences means nothing).

Over several targets there are two summaries (both per seed, then summarised over seeds): the
*mean gap* averages the per-target shares, so a target whose gap is barely above ``MIN_GAP``
weighs as much as one with a large gap and its noisy ratio can dominate; the *total gap* is the
share of the gap summed over the targets, ``sum(IoU - IoU_source) / sum(IoU_oracle - IoU_source)``
(:func:`total_gaps`), which weighs each target by its gap.
"""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any, Mapping, Sequence

from vrkit.recipes.schema import DELTA_NAMES
from vrkit.report.stats import paired_test, summarize
from vrkit.rig.rig import deltas_to_recipe

__all__ = ["ResultRow", "make_rows", "add_gap", "rows_to_csv", "rows_to_json", "markdown_table", "MIN_GAP", "KEY_FIELD", "method_name",
           "summarize_rows", "clean_rows", "select_fractions", "with_val_choice", "mean_gaps", "total_gaps", "compare_methods", "VAL_BEST",
           "plus_minus", "moved_deltas"]

#: The per-seed row field holding the evaluate stage's key.
KEY_FIELD = "key"
#: Oracle-minus-source IoU below which the recovered share is not reported.
MIN_GAP = 0.01

ResultRow = dict  # plain dicts: they go straight to CSV and JSON


def method_name(experiment: str, kind: str, fraction: float | None) -> str:
    return f"{experiment}@{fraction:g}" if kind == "nvs" and fraction is not None else experiment


def make_rows(evaluations: Sequence[tuple[Mapping[str, Any], Mapping[str, Any]]], rig_order: Sequence[str]) -> list[ResultRow]:
    """Per-seed rows from ``(stage.info, metrics)`` pairs, ordered by rig (then as given).

    ``info`` has ``experiment, kind, rig, deltas`` (code units), ``fraction``, ``seed`` and
    ``split`` (``test`` or ``val``); ``metrics`` has ``iou`` and ``iou_per_class``.
    """
    rows = []
    for info, metrics in evaluations:
        deltas = deltas_to_recipe(info.get("deltas") or {})
        row: ResultRow = {
            "row": "seed",
            "seed": int(info.get("seed", 0)),
            "split": info.get("split", "test"),
            "experiment": info["experiment"],
            "kind": info["kind"],
            # A preview's own source model reports as the source model it is.
            "method": info.get("method") or method_name(info["experiment"], info["kind"], info.get("fraction")),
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
        if info.get("key"):  # the evaluate stage's key: another run's report can match this row (vrkit.report.imported)
            row[KEY_FIELD] = info["key"]
        rows.append(row)
    order = {r: i for i, r in enumerate(rig_order)}
    rows.sort(key=lambda r: (order.get(r["rig"], len(order)), r["seed"]))
    return add_gap(rows)


def add_gap(rows: list[ResultRow]) -> list[ResultRow]:
    """Fill ``gap_recovered`` in place from the source and oracle rows of the same rig and seed."""
    def cell(r: ResultRow) -> tuple:
        return r["rig"], r.get("seed"), r.get("split", "test")

    source = {cell(r): r["iou"] for r in rows if r["kind"] == "source"}
    oracle = {cell(r): r["iou"] for r in rows if r["kind"] == "oracle"}
    for r in rows:
        s, o = source.get(cell(r)), oracle.get(cell(r))
        if s is None or o is None or (o - s) < MIN_GAP:
            r["gap_recovered"] = None
        else:
            r["gap_recovered"] = (r["iou"] - s) / (o - s)
    return rows


#: The method-name suffix of an NVS experiment at the fraction picked per target on the validation split.
VAL_BEST = "val"


def select_fractions(rows: Sequence[ResultRow], fractions: Mapping[str, Sequence[float]] | None = None,
                     seeds: Sequence[int] | None = None) -> dict[tuple[str, str], float]:
    """``{(experiment, rig): fraction}``: per NVS experiment and rig, the fraction whose model has
    the best mean IoU over seeds on the validation split (ties: the smaller fraction).

    Only ``split == "val"`` rows are read: the test split never chooses anything. Given the
    recipe's ``fractions`` per experiment and its ``seeds``, a cell is chosen only once every one
    of its fractions is evaluated on every seed: a pick among the fractions finished so far is
    not the experiment's pick, and would change as the run goes on.
    """
    scores: dict[tuple[str, str], dict[float, dict[int, float]]] = {}
    for r in rows:
        if r.get("split") == "val" and r["kind"] == "nvs" and r.get("fraction") is not None:
            cell = scores.setdefault((r["experiment"], r["rig"]), {})
            cell.setdefault(float(r["fraction"]), {})[int(r.get("seed", 0))] = r["iou"]
    choice = {}
    for (experiment, rig), by_fraction in scores.items():
        if fractions is not None and experiment in fractions:
            want = {float(f) for f in fractions[experiment]}
            if set(by_fraction) != want or (seeds is not None and any(set(by_fraction[f]) != set(seeds) for f in want)):
                continue  # not finished: no pick yet
        if len(by_fraction) > 1:
            choice[(experiment, rig)] = max(sorted(by_fraction), key=lambda f: math.fsum(by_fraction[f].values()) / len(by_fraction[f]))
    return choice


def with_val_choice(rows: Sequence[ResultRow], choice: Mapping[tuple[str, str], float]) -> list[ResultRow]:
    """``rows`` plus, per NVS experiment with a validation choice, its test rows at the chosen
    fraction per rig, renamed ``<experiment>@val`` (one per seed, values unchanged)."""
    out = list(rows)
    for r in rows:
        picked = choice.get((r["experiment"], r["rig"]))
        if r.get("split", "test") == "test" and picked is not None and r.get("fraction") == picked:
            out.append({**r, "method": f"{r['experiment']}@{VAL_BEST}"})
    return out


def _cells(rows: Sequence[ResultRow]) -> dict[tuple[str, str], list[ResultRow]]:
    cells: dict[tuple[str, str], list[ResultRow]] = {}
    for r in rows:
        if r.get("split", "test") == "test":
            cells.setdefault((r["method"], r["rig"]), []).append(r)
    return cells


def summarize_rows(rows: Sequence[ResultRow]) -> list[ResultRow]:
    """One summary row per (method, rig) of the test split: mean IoU and per-seed gap over seeds,
    with ``*_std``, ``*_ci_low``, ``*_ci_high`` (95% t-interval), ``n`` and the ``seeds``.

    ``gap_recovered`` is summarised only when every seed of the cell has one.
    """
    out = []
    for (method, rig), cell in _cells(rows).items():
        first = cell[0]
        row: ResultRow = {"row": "summary", "seed": None, "split": "test"}
        row.update({k: first[k] for k in ("experiment", "kind", "method", "fraction", "rig", *DELTA_NAMES)})
        row["n"] = len(cell)
        row["seeds"] = " ".join(str(r["seed"]) for r in sorted(cell, key=lambda r: r["seed"]))
        _put(row, "iou", summarize([r["iou"] for r in cell]))
        for key in first:
            if key.startswith("iou/"):
                row[key] = summarize([r.get(key) for r in cell])["mean"]
        row["frames"] = first.get("frames")
        gaps = [r.get("gap_recovered") for r in cell]
        _put(row, "gap_recovered", summarize(gaps) if all(g is not None for g in gaps) else summarize([]))
        out.append(row)
    return out


def _put(row: ResultRow, name: str, s: Mapping[str, Any]) -> None:
    row[name] = s["mean"]
    row[f"{name}_std"] = s["std"]
    row[f"{name}_ci_low"] = s["ci_low"]
    row[f"{name}_ci_high"] = s["ci_high"]


def _half(row: ResultRow, name: str) -> float | None:
    lo, hi = row.get(f"{name}_ci_low"), row.get(f"{name}_ci_high")
    return None if lo is None or hi is None else (hi - lo) / 2


def _test_rows(rows: Sequence[ResultRow], targets: Sequence[str]) -> list[ResultRow]:
    return [r for r in rows if r.get("split", "test") == "test" and r["rig"] in targets]


def _by_method_and_seed(rows: Sequence[ResultRow], field: str) -> dict[str, dict[int, dict[str, Any]]]:
    """``{method: {seed: {rig: row[field]}}}`` of the compared methods (not source, not oracle)."""
    by: dict[str, dict[int, dict[str, Any]]] = {}
    for r in rows:
        if r["kind"] not in ("source", "oracle"):
            by.setdefault(r["method"], {}).setdefault(r["seed"], {})[r["rig"]] = r.get(field)
    return by


def _on_every_seed(rows: Sequence[ResultRow], usable) -> tuple[set[int], list[str]]:
    """The seeds with source rows, and the targets whose source row is ``usable`` on every one of
    them: a summary over targets must cover the same targets on each seed to be summarised."""
    usable_by_seed: dict[int, set[str]] = {}
    for r in rows:
        if r["kind"] == "source":
            usable_by_seed.setdefault(r["seed"], set())
            if usable(r):
                usable_by_seed[r["seed"]].add(r["rig"])
    common = set.intersection(*usable_by_seed.values()) if usable_by_seed else set()
    return set(usable_by_seed), sorted(common)


def _summaries(per_seed: Mapping[str, dict[int, float]], targets: int) -> dict[str, dict[str, Any]]:
    return {m: {"per_seed": v, "targets": targets, **summarize(list(v.values()))} for m, v in per_seed.items() if v}


def mean_gaps(rows: Sequence[ResultRow], targets: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per method: the gap recovered averaged over ``targets``, computed per seed, then summarised.

    The average is over the targets whose source-to-oracle gap is defined (at least
    :data:`MIN_GAP`) on every seed, so each seed's mean covers the same targets; a seed counts
    for a method when the method has a gap on each of them.
    Returns ``{method: {"per_seed": {seed: mean}, "targets": k, **summarize(...)}}``.
    """
    rows = _test_rows(rows, targets)
    _, need = _on_every_seed(rows, lambda r: r.get("gap_recovered") is not None)  # gap 0 on a source row where defined
    per_seed = {
        method: {seed: math.fsum(gaps[t] for t in need) / len(need)
                 for seed, gaps in seeds.items() if need and all(gaps.get(t) is not None for t in need)}
        for method, seeds in _by_method_and_seed(rows, "gap_recovered").items()
    }
    return _summaries(per_seed, len(need))


def total_gaps(rows: Sequence[ResultRow], targets: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per method: the share of the source-to-oracle gap summed over ``targets``, per seed, then summarised.

    For one seed it is ``sum_t (IoU_t - IoU_source_t) / sum_t (IoU_oracle_t - IoU_source_t)`` over
    the targets where every seed has a source and an oracle IoU (so each seed's share covers the
    same targets); a seed counts for a method when the method has every one of them, and when
    the summed gap is at least :data:`MIN_GAP`. Returns the shape of :func:`mean_gaps`.
    """
    rows = _test_rows(rows, targets)
    source = {(r["seed"], r["rig"]): r["iou"] for r in rows if r["kind"] == "source"}
    oracle = {(r["seed"], r["rig"]): r["iou"] for r in rows if r["kind"] == "oracle"}
    seeds_with_source, need = _on_every_seed(rows, lambda r: (r["seed"], r["rig"]) in oracle)

    def share(seed: int, iou: Mapping[str, float]) -> float | None:
        if seed not in seeds_with_source or not need or not all(t in iou for t in need):
            return None
        gap = math.fsum(oracle[seed, t] - source[seed, t] for t in need)
        return math.fsum(iou[t] - source[seed, t] for t in need) / gap if gap >= MIN_GAP else None

    per_seed = {method: {seed: v for seed, iou in seeds.items() if (v := share(seed, iou)) is not None}
                for method, seeds in _by_method_and_seed(rows, "iou").items()}
    return _summaries(per_seed, len(need))


def compare_methods(rows: Sequence[ResultRow], pairs: Sequence[tuple[str, str]]) -> list[dict[str, Any]]:
    """Paired tests of IoU between two methods on each rig both were evaluated on, over the seeds
    both have there (:func:`vrkit.report.stats.paired_test`)."""
    cells = _cells(rows)
    rigs = list(dict.fromkeys(rig for _, rig in cells))
    out = []
    for a, b in pairs:
        for rig in rigs:
            ra = {r["seed"]: r["iou"] for r in cells.get((a, rig), [])}
            rb = {r["seed"]: r["iou"] for r in cells.get((b, rig), [])}
            seeds = sorted(set(ra) & set(rb))
            if not seeds:
                continue
            test = paired_test([ra[s] for s in seeds], [rb[s] for s in seeds])
            out.append({"rig": rig, "a": a, "b": b, "seeds": seeds, **test})
    return out


def moved_deltas(row: Mapping[str, Any]) -> list[str]:
    """The deltas (of ``DELTA_NAMES``) in which ``row``'s rig differs from the source rig."""
    return [d for d in DELTA_NAMES if abs(row[d]) > 1e-12]


def plus_minus(mean: float | None, half: float | None, digits: int = 3, percent: bool = False) -> str:
    """``0.306 ± 0.021`` (or ``72% ± 9%``); just the mean when there is no interval."""
    if mean is None:
        return ""
    if percent:
        text = f"{100 * mean:.0f}%"
        return text if half is None else f"{text} ± {100 * half:.0f}%"
    text = f"{mean:.{digits}f}"
    return text if half is None else f"{text} ± {half:.{digits}f}"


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


def clean_rows(rows: Sequence[ResultRow]) -> list[ResultRow]:
    """``rows`` with non-finite floats as None (JSON has no NaN)."""
    return [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()} for r in rows]


def rows_to_json(rows: Sequence[ResultRow], meta: Mapping[str, Any]) -> str:
    return json.dumps({**meta, "results": clean_rows(rows)}, indent=2)


_KIND_ORDER = {"source": 0, "source_star": 1, "extrinsic_aug": 2, "nvs": 3, "oracle": 4}


def markdown_table(rows: Sequence[ResultRow], rig_order: Sequence[str], rig_titles: Mapping[str, str] | None = None,
                   mean_gap: Mapping[str, Mapping[str, Any]] | None = None,
                   total_gap: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """A Table-1-style table of summary rows (or per-seed rows of one seed): one line per method,
    one column per rig; ``IoU ± half-width (gap% ± half-width)`` cells, the interval where there
    are several seeds. ``mean_gap`` (from :func:`mean_gaps`) and ``total_gap`` (from
    :func:`total_gaps`) add a column each."""
    rows = [r for r in rows if r.get("split", "test") == "test"]
    rigs = [r for r in rig_order if any(row["rig"] == r for row in rows)]
    methods: list[str] = []
    for row in rows:
        if row["method"] not in methods:
            methods.append(row["method"])
    kind_of = {row["method"]: row["kind"] for row in rows}
    methods.sort(key=lambda m: _KIND_ORDER.get(kind_of[m], 9))
    cell = {(row["method"], row["rig"]): row for row in rows}
    titles = rig_titles or {}
    extra = [(title, g) for title, g in (("mean gap", mean_gap), ("total gap", total_gap)) if g]
    head = "| method | " + " | ".join(titles.get(r, r) for r in rigs) + " |" + "".join(f" {title} |" for title, _ in extra)
    lines = [head, "|" + "---|" * (len(rigs) + 1 + len(extra))]
    for m in methods:
        parts = []
        for r in rigs:
            row = cell.get((m, r))
            if row is None:
                parts.append("")
                continue
            text = plus_minus(row["iou"], _half(row, "iou"))
            gap = row.get("gap_recovered")
            if gap is not None and row["kind"] not in ("source", "oracle"):
                text += f" ({plus_minus(gap, _half(row, 'gap_recovered'), percent=True)})"
            parts.append(text)
        for _, gaps in extra:
            g = gaps.get(m)
            parts.append("" if g is None or kind_of[m] in ("source", "oracle") else plus_minus(g["mean"], g["half_width"], percent=True))
        lines.append(f"| {m} | " + " | ".join(parts) + " |")
    return "\n".join(lines)
