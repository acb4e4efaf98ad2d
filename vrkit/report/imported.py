"""Evaluations finished elsewhere, read back from the ``results.json`` of another run.

A study of several seeds need not run on one machine: seed 0 on one, seeds 1 and 2 on another,
or one session after another on a machine whose run folders do not last. Every per-seed row of a
``results.json`` carries its evaluate stage's key (:mod:`vrkit.recipes.plan`), which covers the
recipe's settings, the seed, the plugins' versions and vrkit's own version. So a row can be
matched to exactly one evaluation of a recipe's plan, and a row from another recipe, other
settings or another vrkit version matches none: it is never mixed in by name alone.

Only what the report needs comes back (IoU per class, frame count); the store's own finished
evaluations always win over a file's, and a file that disagrees with the store on the same
evaluation is reported. Imported results have no example pictures.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from vrkit.errors import ConfigError
from vrkit.report.tables import KEY_FIELD

__all__ = ["ImportedResult", "read_results", "agrees"]
#: IoUs that differ by more than this between a file and the store are reported.
AGREE = 1e-6


@dataclass(frozen=True)
class ImportedResult:
    metrics: dict[str, Any]  # as an evaluate stage's metrics.json: iou, iou_per_class, frames
    source: str  # the file it came from


def read_results(paths: Sequence[str | Path], evaluations: Mapping[str, Mapping[str, Any]],
                 warn: Callable[[str], None]) -> dict[str, ImportedResult]:
    """``{evaluate stage key: result}`` from the ``results.json`` files ``paths``.

    ``evaluations`` maps each evaluate stage key of the recipe's plan to that stage's info (rig,
    seed, split, experiment, fraction): a row must agree with it, or the file was edited. Rows of
    stages not in the plan are left out with one warning per file; a file none of whose rows is
    in the plan is refused, since it cannot be what the user meant.

    Raises:
        ConfigError: a file that cannot be read, is not a vrkit ``results.json``, has a malformed
            row, or holds no evaluation of this plan; or two files that disagree on one evaluation.
    """
    found: dict[str, ImportedResult] = {}
    for path in paths:
        where = str(path)
        rows = _seed_rows(Path(path))
        matched = 0
        for i, row in enumerate(rows):
            key = row.get(KEY_FIELD)
            if not isinstance(key, str) or not key:
                raise ConfigError(f"no stage key ('{KEY_FIELD}'); a results.json written before vrkit recorded "
                                  "keys cannot be matched to a plan", file=where, key=f"results[{i}]")
            info = evaluations.get(key)
            if info is None:
                continue
            _check_row(row, info, where, f"results[{i}]")
            result = ImportedResult(_metrics(row, where, f"results[{i}]"), where)
            earlier = found.get(key)
            if earlier is not None and not agrees(earlier, result.metrics):
                raise ConfigError(f"IoU {result.metrics['iou']:.6f} for {_describe(info)}, but {earlier.source} "
                                  f"has {earlier.metrics['iou']:.6f} for the same evaluation", file=where, key=f"results[{i}].iou")
            found.setdefault(key, result)
            matched += 1
        if not matched:
            raise ConfigError(_nothing_matched(rows, evaluations), file=where)
        if matched < len(rows):
            warn(f"vrkit: warning: {where}: {len(rows) - matched} of its {len(rows)} results are not evaluations of "
                 "this recipe (other seeds, settings or vrkit version); left out")
    return found


def _nothing_matched(rows: Sequence[Mapping[str, Any]], evaluations: Mapping[str, Mapping[str, Any]]) -> str:
    """Why no row of a file is in the plan, in the one case the rows themselves can tell: other seeds only."""
    theirs = sorted({r.get("seed") for r in rows if isinstance(r.get("seed"), int)})
    ours = sorted({int(info.get("seed", 0)) for info in evaluations.values()})
    if theirs and not set(theirs) & set(ours):
        ours_listed = ", ".join(map(str, ours))
        return (f"its {len(rows)} results are all of seed(s) {', '.join(map(str, theirs))}, which this recipe does not "
                f"run (seeds: {ours_listed}), so none can be reused; to run seed(s) {ours_listed} beside them: "
                f"--set 'seeds={sorted(set(theirs) | set(ours))}'")
    return (f"none of its {len(rows)} results is an evaluation of this recipe (their stage keys differ: another "
            "recipe, other settings, or another vrkit version)")


def agrees(imported: ImportedResult, metrics: Mapping[str, Any]) -> bool:
    """Whether ``metrics`` (a stage's, or another file's) has the same IoU as ``imported``, within :data:`AGREE`."""
    return abs(float(metrics["iou"]) - imported.metrics["iou"]) <= AGREE


def _seed_rows(path: Path) -> list[dict[str, Any]]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError("no such file", file=str(path)) from None
    except IsADirectoryError:
        raise ConfigError("is a folder; give the results.json file of a run folder", file=str(path)) from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ConfigError(f"cannot be read as JSON ({type(err).__name__})", file=str(path)) from None
    results = data.get("results") if isinstance(data, dict) else None
    if not isinstance(results, list) or not all(isinstance(r, dict) for r in results):
        raise ConfigError("is not a vrkit results.json (expected an object with a 'results' list of rows)", file=str(path))
    rows = [r for r in results if r.get("row") == "seed"]
    if not rows:
        raise ConfigError(f"holds no per-seed results (rows with row: seed) among its {len(results)} rows", file=str(path))
    return rows


def _check_row(row: Mapping[str, Any], info: Mapping[str, Any], path: str, where: str) -> None:
    """A row whose key is in the plan must describe that stage: otherwise the file was edited."""
    want = {"rig": info.get("rig"), "seed": int(info.get("seed", 0)), "split": info.get("split", "test"),
            "experiment": info.get("experiment"), "fraction": info.get("fraction")}
    for field, value in want.items():
        if row.get(field) != value:
            raise ConfigError(f"{row.get(field)!r}, but the row's stage key is the evaluation {_describe(info)}; "
                              "the file was edited", file=path, key=f"{where}.{field}")


def _metrics(row: Mapping[str, Any], path: str, where: str) -> dict[str, Any]:
    def unit(name: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not 0 <= value <= 1:
            raise ConfigError(f"{value!r}; expected an IoU between 0 and 1", file=path, key=f"{where}.{name}")
        return float(value)

    frames = row.get("frames")
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise ConfigError(f"{frames!r}; expected a frame count", file=path, key=f"{where}.frames")
    per_class = {k.split("/", 1)[1]: unit(k, v) for k, v in row.items() if k.startswith("iou/")}
    return {"iou": unit("iou", row.get("iou")), "iou_per_class": per_class, "frames": frames}


def _describe(info: Mapping[str, Any]) -> str:
    fraction = info.get("fraction")
    method = info.get("experiment", "?") + (f"@{fraction:g}" if fraction is not None else "")
    return f"{method} on {info.get('rig')}, seed {info.get('seed', 0)}, {info.get('split', 'test')} split"
