"""The report of a run: results tables, a Table-1-style ``report.md``, plots, example pictures and
a self-contained ``report.html`` (pictures embedded as base64), all at the top of the run folder::

    results.csv  results.json  report.md  report.html
    plots/iou_vs_<delta>.png
    examples/bev_<rig>.png         input image, BEV label, each method's prediction on that rig
    examples/nvs_<stage>.png       source view, synthesized view, rendered target view

It reads finished stage folders only (see :mod:`vrkit.runner`), so it is cheap and always
rewritten; evaluations not finished yet are listed as missing instead of failing the report.
Every file is written atomically.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from vrkit.cache import atomic_write_bytes, atomic_write_text
from vrkit.recipes import SOURCE, Recipe, build_plan
from vrkit.recipes.plan import TRAIN_DATA
from vrkit.recipes.schema import DELTA_NAMES
from vrkit.report.figures import bev_picture, camera_picture, delta_plot, example_row, png
from vrkit.report.imported import agrees, read_results
from vrkit.report.preview import PREVIEW_KIND, preview_markdown, preview_rows, preview_series, summarize_previews
from vrkit.report.preview import SCORES as PREVIEW_SCORES
from vrkit.report.stats import ALPHA, FAMILY_METHOD, INTERVAL_METHOD, TEST_METHOD, holm, paired_test
from vrkit.report.tables import (
    VAL_BEST,
    clean_rows,
    compare_methods,
    make_rows,
    markdown_table,
    mean_gaps,
    moved_deltas,
    total_gaps,
    rows_to_csv,
    rows_to_json,
    select_fractions,
    summarize_rows,
    with_val_choice,
)

__all__ = ["write_report", "collect", "plot_series"]

def collect(recipe: Recipe, out: Path, results: Sequence[str | Path] = ()) -> dict[str, Any]:
    """Finished evaluate, train and transform stages of ``recipe``'s full plan, in the stage store
    of the run folder ``out`` (``outputs.stages`` when the recipe names a shared one).

    ``results``: ``results.json`` files of other runs (:mod:`vrkit.report.imported`); an
    evaluation the store lacks is taken from them (folder and prepared data None), and
    ``found["imported"]`` counts them per file."""
    from vrkit.store import StageStore, stages_dir

    def warn(line: str) -> None:
        print(line, file=sys.stderr)

    plan = build_plan(recipe)
    store = StageStore(stages_dir(recipe, out))
    imported = read_results(results, {s.key: s.info for s in plan if s.kind == "evaluate"}, warn)
    found: dict[str, Any] = {"evaluate": [], "missing": [], "train": {}, "transform": [], "prepare": {},
                             "imported": {str(p): 0 for p in results}}
    for stage in plan:
        folder = store.find(stage.key, stage.kind)
        if stage.kind == "evaluate":
            other = imported.get(stage.key)
            if folder is None:
                if other is None:
                    found["missing"].append(stage.id)
                else:
                    found["evaluate"].append((stage, None, other.metrics, None))
                    found["imported"][other.source] += 1
                continue
            metrics = json.loads((folder / "metrics.json").read_text())
            if other is not None and not agrees(other, metrics):
                warn(f"vrkit: warning: {other.source}: {stage.id} has IoU {other.metrics['iou']:.6f} there and "
                     f"{float(metrics['iou']):.6f} in {store.root}; the report uses the stage store's")
            prep = store.find(stage.dep_keys[1], "prepare")
            found["evaluate"].append((stage, folder, metrics, prep))
        elif stage.kind == "train" and folder is not None:
            found["train"][stage.id] = store.done(folder)
        elif stage.kind == "transform" and folder is not None:
            found["transform"].append((stage, folder))
        elif stage.kind == "prepare" and folder is not None:
            found["prepare"][stage.id] = store.done(folder)
    return found


def plot_series(rows: list[dict], delta: str) -> dict[str, list[tuple[float, ...]]]:
    """``{method: [(delta value, iou)]}`` for the rigs that move along ``delta`` (and the source rig).

    ``rows`` are summary rows (or the rows of one seed). Where a row has an interval over seeds
    the point is ``(delta value, mean iou, half-width)``: the plot draws it as an error bar.
    A rig counts when ``delta`` is one of its non-zero deltas (paired sweeps plot against each
    of their deltas); the source rig gives the point at 0. Methods evaluated only on targets
    (source*, oracle) take the source model's source-rig IoU at 0: on the source rig the source
    model *is* their model.
    """
    def point(x: float, r: dict) -> tuple[float, ...]:
        lo, hi = r.get("iou_ci_low"), r.get("iou_ci_high")
        return (x, r["iou"]) if lo is None or hi is None else (x, r["iou"], (hi - lo) / 2)

    series: dict[str, list[tuple[float, ...]]] = {}
    source_row = next((r for r in rows if r["kind"] == "source" and r["rig"] == SOURCE), None)
    for r in rows:
        moved = moved_deltas(r)
        if r["rig"] == SOURCE or not moved:
            series.setdefault(r["method"], []).append(point(0.0, r))
        elif delta in moved:
            series.setdefault(r["method"], []).append(point(r[delta], r))
    for r in rows:
        if r["kind"] in ("source_star", "oracle") and source_row is not None:
            pts = series.setdefault(r["method"], [])
            if not any(p[0] == 0.0 for p in pts):
                pts.append(point(0.0, source_row))
    return {m: p for m, p in series.items() if len(p) > 0}


def _write(path: Path, data: str | bytes) -> None:
    if isinstance(data, str):
        atomic_write_text(path, data)
    else:
        atomic_write_bytes(path, data)


def _b64(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode()


def _bev_examples(recipe: Recipe, found: dict[str, Any], limit: int) -> dict[str, bytes]:
    """Per rig: the input image, the label and each method's prediction, for frames spread over the test set."""
    from vrkit.prepared import load_prepared
    from vrkit.training.task import counted_cells

    by_rig: dict[str, list] = {}
    first_seed = recipe.seeds[0]
    for stage, folder, metrics, prep in found["evaluate"]:
        # one picture per method: the first seed's model on the test frames
        # (imported results have no folder, so no pictures)
        # (a preview's frames are synthesized, not the rig's: its pictures are the NVS examples)
        if folder is not None and stage.info.get("split", "test") == "test" and stage.info.get("seed", first_seed) == first_seed \
                and stage.info.get("kind") != PREVIEW_KIND:
            by_rig.setdefault(stage.info["rig"], []).append((stage, folder, prep))
    pictures: dict[str, bytes] = {}
    for rig, evals in by_rig.items():
        prep = evals[0][2]
        if prep is None or limit <= 0:
            continue
        data = load_prepared(prep)
        saved = [torch.load(folder / "examples.pt", weights_only=True) for _, folder, _ in evals]
        frames = [int(i) for i in saved[0].get("index", [])][:limit]
        rows = []
        for k, f in enumerate(frames):
            label = data["bev"][f, 0]
            ignored = None
            if recipe.min_visibility > 0:
                ignored = ~counted_cells(label, data["visibility"][f, 0].float(), recipe.min_visibility)
            bev = bev_picture(label, ignored=ignored)
            tiles = [("input", camera_picture(data["images"][f], bev.shape[0])), ("label", bev)]
            for (stage, folder, _), ex in zip(evals, saved):
                if [int(i) for i in ex.get("index", [])][k:k + 1] == [f]:
                    name = stage.info.get("experiment", "?")
                    if stage.info.get("fraction") is not None:
                        name += f"@{stage.info['fraction']:g}"
                    tiles.append((name, bev_picture(label, ex["prob"][k, 0].float() / 255, ignored=ignored)))
            rows.append(example_row(tiles))
        if not rows:
            continue
        width = max(r.shape[1] for r in rows)
        rows = [np.concatenate([r, np.full((r.shape[0], width - r.shape[1], 3), 255, np.uint8)], 1) for r in rows]
        pictures[rig] = png(np.concatenate(rows, 0))
    return pictures


def _nvs_examples(found: dict[str, Any]) -> dict[str, bytes]:
    pictures = {}
    for stage, folder in found["transform"]:
        path = folder / "examples.pt"
        if not path.is_file():
            continue
        ex = torch.load(path, weights_only=True)
        rows = []
        for k in range(len(ex["target"])):
            h = int(ex["source"][k].shape[-2]) * 2
            tiles = [
                ("source view", camera_picture(ex["source"][k], h)),
                (f"synthesized {ex['target'][k]}", camera_picture(ex["synthesized"][k], h)),
                (f"rendered {ex['target'][k]}", camera_picture(ex["rendered"][k], h)),
            ]
            rows.append(example_row(tiles))
        if rows:
            name = stage.id.split("/", 1)[1].replace("/", "_")
            pictures[name] = png(np.concatenate(rows, 0))
    return pictures


def write_report(plan: Any, recipe: Recipe, out: str | Path, eval_folders: Mapping[str, Path] | None = None,
                 extra: Mapping[str, Path] | None = None, results: Sequence[str | Path] = ()) -> str:
    """Write every report file into ``out``; return a one-line summary.

    ``plan``, ``eval_folders`` and ``extra`` are accepted for the runner's convenience; the
    report always reads the recipe's full plan so that ``--only`` runs report everything done.
    ``results``: ``results.json`` files of other runs whose evaluations of this plan count too
    (:func:`collect`).
    """
    out = Path(out)
    found = collect(recipe, out, results)
    rig_order = [TRAIN_DATA, SOURCE, *recipe.target_names] if recipe.data.cross_domain else [SOURCE, *recipe.target_names]
    # Previews are predictions, not methods: their own section, not the main table, gaps and tests.
    rows = make_rows([({**s.info, "key": s.key}, m) for s, _, m, _ in found["evaluate"] if s.info.get("kind") != PREVIEW_KIND],
                     rig_order)
    previews = preview_rows([(s, m) for s, _, m, _ in found["evaluate"]])
    preview_study = summarize_previews(previews, recipe.target_names)
    study = summarize_study(recipe, rows)
    summary = study["summary"]
    trains = {k: {"seconds": v.get("seconds"), **(v.get("summary") or {})} for k, v in found["train"].items()}
    meta = {
        "recipe": recipe.name,
        "seeds": list(recipe.seeds),
        "statistics": {"interval": INTERVAL_METHOD, "test": TEST_METHOD, "multiple_comparisons": FAMILY_METHOD,
                       "gap_recovered": "computed per seed from that seed's source and oracle, then summarised",
                       "fraction_choice": "per NVS experiment and target, the fraction with the best mean IoU on "
                                          "data.val_split (never the test split)"},
        "written": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "classes": list(recipe.grid.class_names),
        "missing": found["missing"],
        "imported": found["imported"],
        "train": trains,
        "units": {"yaw": "deg", "pitch": "deg", "roll": "deg", "height": "m", "depth": "m", "lateral": "m"},
        "domain": domain_gap(recipe, summary),
        "min_visibility": recipe.min_visibility,
        "model": model_summary(recipe),
    }
    _write(out / "results.csv", rows_to_csv([*rows, *summary, *previews, *preview_study["cells"]]))
    _write(out / "results.json", rows_to_json(rows, {**meta, "summary": clean_rows(summary), "mean_gap": study["mean_gap"],
                                                     "total_gap": study["total_gap"],
                                                     "preview": {"rows": clean_rows(previews),
                                                                 "summary": clean_rows(preview_study["cells"]),
                                                                 "overall": preview_study["overall"],
                                                                 "scores": dict(PREVIEW_SCORES)},
                                                     "fraction_choice": study["fraction_choice_list"],
                                                     "comparisons": study["comparisons"]}))

    plots: dict[str, bytes] = {}
    shown = study["shown"]
    bars = " (bars: 95% interval over seeds)" if len(recipe.seeds) > 1 else ""
    if recipe.outputs.plots and shown:
        moving = {d for r in shown for d in moved_deltas(r)}
        for d in [d for d in DELTA_NAMES if d in moving]:
            plots[d] = delta_plot(d, plot_series(shown, d), title=f"{recipe.name}: IoU against {d}{bars}")
            _write(out / "plots" / f"iou_vs_{d}.png", plots[d])
    if recipe.outputs.plots and preview_study["cells"]:
        moving = {d for c in preview_study["cells"] for d in moved_deltas(c)}
        for d in [d for d in DELTA_NAMES if d in moving]:
            series = preview_series(preview_study["cells"], d)
            if series:
                plots[f"preview_{d}"] = delta_plot(d, series, title=f"{recipe.name}: predicted and measured IoU against {d}{bars}")
                _write(out / "plots" / f"preview_vs_{d}.png", plots[f"preview_{d}"])
    examples = _bev_examples(recipe, found, int(recipe.outputs.examples))
    for rig, data in examples.items():
        _write(out / "examples" / f"bev_{rig}.png", data)
    nvs = _nvs_examples(found) if recipe.outputs.examples else {}
    for name, data in nvs.items():
        _write(out / "examples" / f"nvs_{name}.png", data)

    gap_columns = _has_gap(shown)
    tables = {"main": markdown_table(shown, rig_order, mean_gap=study["mean_gap"] if gap_columns else None,
                                   total_gap=study["total_gap"] if gap_columns else None),
              "fractions": markdown_table(study["fraction_rows"], rig_order) if study["fraction_rows"] else "",
              "choice": _choice_table(study["fraction_choice"]),
              "comparisons": _comparison_table(study["comparisons"])}
    tables["preview"] = preview_markdown(preview_study, recipe.seeds)
    md = _markdown(recipe, rows, tables, meta, plots, examples, nvs)
    _write(out / "report.md", md)
    if recipe.outputs.html:
        _write(out / "report.html", _html(recipe, tables, rows, meta, plots, examples, nvs))
    missing = f", {len(found['missing'])} evaluations not run yet" if found["missing"] else ""
    seeds = f" over {len(recipe.seeds)} seeds" if len(recipe.seeds) > 1 else ""
    read = f" ({sum(found['imported'].values())} read from {len(found['imported'])} results file(s))" if found["imported"] else ""
    return f"{len(rows)} results{seeds}{read}{missing}; report in {out / 'report.md'}"


def _has_gap(rows: list[dict]) -> bool:
    return any(r.get("gap_recovered") is not None and r["kind"] not in ("source", "oracle") for r in rows)


def default_pairs(shown: list[dict]) -> list[tuple[str, str]]:
    """What the report tests: every method against the source model (does it help?), and every
    two NVS methods against each other (which synthesizer is better?)."""
    kinds = {r["method"]: r["kind"] for r in shown}
    source = [m for m, k in kinds.items() if k == "source"]
    others = [m for m, k in kinds.items() if k not in ("source", "oracle")]
    pairs = [(m, source[0]) for m in others] if source else []
    nvs = [m for m in others if kinds[m] == "nvs"]
    pairs += [(a, b) for i, a in enumerate(nvs) for b in nvs[i + 1:]]
    return pairs


def summarize_study(recipe: Recipe, rows: list[dict]) -> dict[str, Any]:
    """Everything the report derives from the per-seed rows.

    ``summary``: one row per cell (mean, sd, interval); ``shown``: the cells of the main table (an
    NVS experiment with a validation choice shows its ``@val`` row, not each fraction);
    ``fraction_rows``: the per-fraction cells left out of it; ``fraction_choice``; ``mean_gap``
    and ``total_gap`` per method; ``comparisons``: paired tests per rig and on both gaps over the targets.
    """
    swept = {e.name: e.fractions for e in recipe.experiments if e.kind == "nvs" and len(e.fractions) > 1}
    choice = select_fractions(rows, swept, recipe.seeds)
    full = with_val_choice(rows, choice)
    summary = summarize_rows(full)
    chosen_exps = {exp for exp, _ in choice}
    per_fraction = [r for r in summary if r["kind"] == "nvs" and r["experiment"] in chosen_exps and not r["method"].endswith(f"@{VAL_BEST}")]
    shown = [r for r in summary if r not in per_fraction]
    gaps, totals = mean_gaps(full, recipe.target_names), total_gaps(full, recipe.target_names)
    pairs = default_pairs(shown)
    comparisons = compare_methods(full, pairs)
    for name, over in (("mean gap", gaps), ("total gap", totals)):  # the same test on the per-seed gaps over the targets
        for a, b in pairs:
            ga, gb = over.get(a), over.get(b)
            if ga and gb:
                seeds = sorted(set(ga["per_seed"]) & set(gb["per_seed"]))
                if seeds:
                    test = paired_test([ga["per_seed"][s] for s in seeds], [gb["per_seed"][s] for s in seeds])
                    comparisons.append({"rig": name, "a": a, "b": b, "seeds": seeds, **test})
    for c, adjusted in zip(comparisons, holm([c["p"] for c in comparisons])):
        c["p_holm"], c["significant_holm"] = adjusted, adjusted is not None and adjusted < ALPHA
    return {"summary": summary, "shown": shown, "fraction_rows": per_fraction, "fraction_choice": choice,
            "fraction_choice_list": [{"experiment": e, "rig": r, "fraction": f} for (e, r), f in choice.items()],
            "mean_gap": gaps,
            "total_gap": totals,
            "comparisons": comparisons}


def _choice_table(choice: dict) -> str:
    if not choice:
        return ""
    lines = ["| experiment | rig | fraction picked on the validation split |", "|---|---|---|"]
    lines += [f"| {e} | {r} | {f:g} |" for (e, r), f in choice.items()]
    return "\n".join(lines)


def _comparison_table(comparisons: list[dict]) -> str:
    if not any(c["n"] >= 2 for c in comparisons):
        return ""
    tested = sum(1 for c in comparisons if c.get("p_holm") is not None)
    lines = [f"| rig | method | against | seeds | mean difference (95% interval) | p | significant | p, Holm over {tested} tests "
             "| significant after Holm |", "|---|---|---|---|---|---|---|---|---|"]
    for c in comparisons:
        if c["n"] < 2:
            continue
        pct = c["rig"] in ("mean gap", "total gap")
        scale, unit = (100, " pp") if pct else (1, "")
        diff = f"{scale * c['mean_diff']:+.{0 if pct else 3}f}{unit} ({scale * c['ci_low']:+.{0 if pct else 3}f}, {scale * c['ci_high']:+.{0 if pct else 3}f})"
        holm_p = "" if c.get("p_holm") is None else f"{c['p_holm']:.3f}"
        lines.append(f"| {c['rig']} | {c['a']} | {c['b']} | {c['n']} | {diff} | {c['p']:.3f} | {'yes' if c['significant'] else 'no'} "
                     f"| {holm_p} | {'yes' if c.get('significant_holm') else 'no'} |")
    return "\n".join(lines)


def domain_gap(recipe: Recipe, rows: list[dict]) -> dict[str, Any] | None:
    """With ``data.test``: what was trained and tested on, and the source model's IoU on each
    kind of data at the source rig (their difference is the domain gap in every result). None without."""
    if not recipe.data.cross_domain:
        return None
    d = recipe.data
    iou = {r["rig"]: r["iou"] for r in rows if r["kind"] == "source"}
    own, other = iou.get(TRAIN_DATA), iou.get(SOURCE)
    return {
        "train_data": f"{d.adapter.name} ({d.train_split}; its own test split: {d.test_split})",
        "eval_data": f"{d.test.adapter.name} ({d.test.split}; oracles train on {d.test.train_split})",
        "source_iou_train_data": own,
        "source_iou_eval_data": other,
        "gap": None if own is None or other is None else own - other,
    }


def _visibility_note(recipe: Recipe) -> str:
    if recipe.min_visibility <= 0:
        return ""
    return (f" Cells of objects less than {100 * recipe.min_visibility:g}% visible from the evaluated rig are left out "
            "(grid.min_visibility): nothing in the images shows them.")


def _example_legend(recipe: Recipe) -> str:
    legend = "white: hit, red: false positive, blue: miss"
    if recipe.min_visibility > 0:
        legend += ", grey: not scored (grid.min_visibility)"
    return legend


def _domain_lines(meta: dict) -> list[str]:
    g = meta.get("domain")
    if not g:
        return []
    lines = ["## Domain gap", "",
             f"Models train on **{g['train_data']}** and are evaluated on **{g['eval_data']}**, as the paper trains "
             f"on real data and tests in simulation. Every IoU except the `{TRAIN_DATA}` column (the source model on the "
             "training data's own test split) includes that domain gap."]
    if g["gap"] is not None:
        lines.append(f"At the source rig the source model scores {g['source_iou_train_data']:.3f} on its own kind of data "
                     f"and {g['source_iou_eval_data']:.3f} on the evaluation data: a domain gap of {g['gap']:+.3f} IoU, "
                     "before any change of viewpoint. Oracles train on the evaluation data (the target domain).")
    return [*lines, ""]


def model_summary(recipe: Recipe) -> dict[str, Any]:
    """The model the report is about: plugin name, its options (the variant among them) and the checkpoint it started from."""
    ckpt = recipe.checkpoint
    return {"name": recipe.model.name, "options": dict(recipe.model.options),
            "checkpoint": None if ckpt is None else {"path": str(ckpt.path), "sha256": ckpt.sha256}}


def _model_line(meta: dict) -> str:
    m = meta["model"]
    options = m["options"]
    variant = options.get("variant", "compact" if m["name"] in ("lss", "cvt") else None)
    text = f"Model: `{m['name']}`" + (f", variant `{variant}`" if variant else "")
    others = {k: v for k, v in options.items() if k != "variant"}
    if others:
        text += ", options " + ", ".join(f"{k}={v}" for k, v in sorted(others.items()))
    ckpt = m["checkpoint"]
    if ckpt is None:
        return text + "; trained from scratch."
    return text + f"; from checkpoint `{Path(ckpt['path']).name}` (SHA-256 {ckpt['sha256'][:16]}...)."


def _train_lines(meta: dict) -> list[str]:
    lines = []
    for sid, t in meta["train"].items():
        lines.append(f"- `{sid}`: {t.get('steps')} steps on {t.get('frames')} frames in {t.get('seconds')} s "
                     f"({t.get('samples_per_s')} samples/s), final loss {t.get('final_loss') if t.get('final_loss') is None else round(t['final_loss'], 4)}")
    return lines


#: What the two gap columns over the targets are (vrkit.report.tables explains why there are two).
_GAP_COLUMNS = (" Mean gap: the per-target shares averaged over the targets where every seed has a gap (a target "
                "with a small gap weighs as much as one with a large gap). Total gap: the share of the gap summed over the targets, "
                "sum(IoU - IoU_source) / sum(IoU_oracle - IoU_source), which weighs each target by its gap.")


def _seeds_note(recipe: Recipe, incomplete: bool = False) -> str:
    seeds = recipe.seeds
    if len(seeds) < 2:
        return (f" One seed ({seeds[0]}): no interval; run `--set seeds=[0,1,2]` for means with 95% intervals "
                "(differences of a few points between cells are within seed noise)." + _GAP_COLUMNS)
    # The report of a run still under way must not say that every cell averages every seed.
    listed = ", ".join(map(str, seeds))
    over = (f"the seeds each cell has of {len(seeds)} ({listed}; the evaluations not run yet are listed at the end, "
            "and a cell of one seed has no ±)" if incomplete else f"{len(seeds)} seeds ({listed})")
    return (f" Mean over {over} ± the half-width of the {INTERVAL_METHOD}; "
            "the gap share is computed per seed (that seed's source and oracle), then summarised, and so are both gap "
            "columns." + _GAP_COLUMNS)


def _statistics_lines(recipe: Recipe, tables: dict) -> list[str]:
    lines = []
    if tables["choice"]:
        lines += ["## NVS fractions", "",
                  f"Each NVS experiment trains with several fractions of re-rendered frames; the `@{VAL_BEST}` row takes, per "
                  f"target, the fraction whose models score best on the validation split `{recipe.data.val_split}` "
                  "(held-out scenes of the training towns), never on test frames.", "", tables["choice"], "",
                  "Every fraction on the test split:", "", tables["fractions"], ""]
    if tables["comparisons"]:
        lines += ["## Paired comparisons", "",
                  f"Test: {TEST_METHOD}. Differences are `method` minus `against` in IoU (mean and total gap: in percentage "
                  f"points of the gap share). With {len(recipe.seeds)} seeds a difference needs to be large and consistent to be "
                  "significant. "
                  f"The report runs many tests, so some fall below 5% by chance; the last columns use {FAMILY_METHOD}.", "",
                  tables["comparisons"], ""]
    return lines


def _markdown(recipe, rows, tables, meta, plots, examples, nvs) -> str:
    lines = [f"# vrkit report: {recipe.name}", "", f"Written {meta['written']}. Classes: {', '.join(meta['classes'])}.",
             "Dataset-level IoU (logits > 0) on the test split, per rig. In parentheses: the share of the "
             "source-to-oracle gap the method recovers on that rig, (IoU - IoU_source) / (IoU_oracle - IoU_source)."
             + _visibility_note(recipe) + _seeds_note(recipe, bool(meta["missing"])), "", _model_line(meta), "", tables["main"], ""]
    lines += tables.get("preview") or []
    lines += _statistics_lines(recipe, tables)
    if meta["missing"]:
        lines += [f"Not run yet: {', '.join(meta['missing'])}", ""]
    lines += _imported_lines(meta)
    lines += _domain_lines(meta)
    lines += ["## Training", "", *_train_lines(meta), ""]
    if plots:
        lines += ["## Plots", ""] + [_plot_link(d) for d in plots] + [""]
    if examples:
        lines += [f"## Examples: input, label, predictions ({_example_legend(recipe)})", ""]
        lines += [f"![{r}](examples/bev_{r}.png)" for r in examples] + [""]
    if nvs:
        lines += ["## View synthesis: source, synthesized, rendered target", ""]
        lines += [f"![{n}](examples/nvs_{n}.png)" for n in nvs] + [""]
    lines += ["Full results: `results.csv`, `results.json`."]
    return "\n".join(lines) + "\n"


def _plot_link(name: str) -> str:
    if name.startswith("preview_"):
        d = name[len("preview_"):]
        return f"![predicted and measured IoU against {d}](plots/preview_vs_{d}.png)"
    return f"![IoU against {name}](plots/iou_vs_{name}.png)"


def _imported_lines(meta) -> list[str]:
    if not meta["imported"]:
        return []
    files = "; ".join(f"{n} from `{path}`" for path, n in meta["imported"].items())
    return [f"Evaluations run elsewhere, read back from results files (matched by stage key): {files}.", ""]


def _md_table_to_html(table: str) -> str:
    lines = [l for l in table.splitlines() if l.strip()]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    body = [[c.strip() for c in l.strip("|").split("|")] for l in lines[2:]]
    out = ["<table><thead><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr></thead><tbody>"]
    for r in body:
        out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _html(recipe, tables, rows, meta, plots, examples, nvs) -> str:
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>vrkit report: {html.escape(recipe.name)}</title>",
        "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}"
        "td:first-child,th:first-child{text-align:left}img{max-width:100%;margin:4px 0}</style></head><body>",
        f"<h1>vrkit report: {html.escape(recipe.name)}</h1>",
        f"<p>Written {html.escape(meta['written'])}. Dataset-level IoU (logits &gt; 0) per rig; in parentheses the "
        f"share of the source-to-oracle gap recovered.{html.escape(_visibility_note(recipe) + _seeds_note(recipe, bool(meta['missing']))).replace('`', '')}</p>",
        f"<p>{html.escape(_model_line(meta)).replace('`', '')}</p>",
        _md_table_to_html(tables["main"]),
    ]
    for line in [*(tables.get("preview") or []), *_statistics_lines(recipe, tables)]:
        if line.startswith("|"):
            parts.append(_md_table_to_html(line))
        elif line.startswith("## "):
            parts.append(f"<h2>{html.escape(line[3:])}</h2>")
        elif line:
            parts.append(f"<p>{html.escape(line).replace('`', '')}</p>")
    if meta["missing"]:
        parts.append(f"<p>Not run yet: {html.escape(', '.join(meta['missing']))}</p>")
    for line in _imported_lines(meta)[:1]:
        parts.append(f"<p>{html.escape(line).replace('`', '')}</p>")
    domain = _domain_lines(meta)
    if domain:
        parts.append("<h2>Domain gap</h2>" + "".join(f"<p>{html.escape(l).replace('**', '')}</p>" for l in domain[2:] if l))
    parts.append("<h2>Training</h2><ul>" + "".join(f"<li>{html.escape(l[2:])}</li>" for l in _train_lines(meta)) + "</ul>")
    if plots:
        parts.append("<h2>Plots</h2>" + "".join(f"<img alt='{html.escape(d)}' src='{_b64(b)}'>" for d, b in plots.items()))
    if examples:
        parts.append(f"<h2>Examples</h2><p>Input, label, predictions ({html.escape(_example_legend(recipe))}).</p>")
        parts += [f"<h3>{html.escape(r)}</h3><img alt='{html.escape(r)}' src='{_b64(b)}'>" for r, b in examples.items()]
    if nvs:
        parts.append("<h2>View synthesis</h2><p>Source view, synthesized view, rendered target view.</p>")
        parts += [f"<h3>{html.escape(n)}</h3><img alt='{html.escape(n)}' src='{_b64(b)}'>" for n, b in nvs.items()]
    parts.append("</body></html>")
    return "\n".join(parts)
