"""The thirteen nuScenes v1.0 JSON tables: reading them once, indexing them, refusing bad ones.

Convention:
    Every row has a ``token``; foreign keys end in ``_token``; a missing ``prev``/``next`` link
    is ``""``. Quaternions are w, x, y, z; annotation ``size`` is w, l, h; timestamps are Unix
    microseconds. ``filename`` is relative to the data root and may not leave it.
"""

from __future__ import annotations

import json
import os
import posixpath
from pathlib import Path
from typing import Any, Iterable, Mapping

from vrkit.errors import DataError

__all__ = ["TABLE_NAMES", "VISIBILITY_LEVELS", "LIDAR", "SPLITS_FILE", "Tables", "load_tables", "safe_path", "visibility_fraction",
           "visibility_token"]

#: A ``{split: [scene names]}`` file in the version folder (written by the exporter) that names the splits.
#: Here, below both the reader and the exporter, so neither imports the other.
SPLITS_FILE = "splits.json"

LIDAR = "LIDAR_TOP"

#: The tables nuscenes-devkit loads (all must exist; only ``map`` must be non-empty).
TABLE_NAMES: tuple[str, ...] = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)

# Fields each reader-relevant table must carry (extra fields are kept and ignored).
_REQUIRED: dict[str, tuple[str, ...]] = {
    "category": ("token", "name"),
    "attribute": ("token", "name"),
    "visibility": ("token", "level"),
    "instance": ("token", "category_token"),
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "ego_pose": ("token", "translation", "rotation", "timestamp"),
    "log": ("token",),
    "scene": ("token", "name", "log_token", "first_sample_token"),
    "sample": ("token", "timestamp", "scene_token", "next", "prev"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "filename", "timestamp", "is_key_frame"),
    "sample_annotation": ("token", "sample_token", "instance_token", "visibility_token", "translation", "size", "rotation"),
    "map": ("token", "log_tokens", "filename"),
}

#: nuScenes visibility tokens: (level, lower and upper visible fraction across all cameras).
VISIBILITY_LEVELS: dict[str, tuple[str, float, float]] = {
    "1": ("v0-40", 0.0, 0.4),
    "2": ("v40-60", 0.4, 0.6),
    "3": ("v60-80", 0.6, 0.8),
    "4": ("v80-100", 0.8, 1.0),
}


def visibility_fraction(token: str) -> float:
    """The visible fraction vrkit assigns to a visibility token: the middle of its bin, 1 for ``""``.

    Mid-bin values keep thresholds at the bin edges exact (CVT's ``min_visibility=2`` is
    ``fraction >= 0.4``) and survive an export round trip (:func:`visibility_token`).

    Example:
        >>> visibility_fraction("2"), visibility_fraction("")
        (0.5, 1.0)
    """
    if token == "":
        return 1.0
    _, lo, hi = VISIBILITY_LEVELS[token]
    return (lo + hi) / 2


def visibility_token(fraction: float) -> str:
    """The visibility token of a visible fraction in [0, 1] (bins ``[0, .4), [.4, .6), [.6, .8), [.8, 1]``)."""
    for token, (_, lo, hi) in VISIBILITY_LEVELS.items():
        if fraction < hi:
            return token
    return "4"


def safe_path(root: Path, filename: Any, *, what: str) -> Path:
    """``root / filename`` for a relative ``filename`` that stays inside ``root``; DataError otherwise.

    The check is on the text (no file system access), so indexing stays fast; symbolic links
    inside the root (a common way to share ``samples/``) are allowed.
    """
    if not isinstance(filename, str) or not filename:
        raise DataError(f"{what}: expected a non-empty relative filename, got {filename!r}")
    norm = posixpath.normpath(filename.replace("\\", "/"))
    if posixpath.isabs(norm) or norm == ".." or norm.startswith("../") or os.path.isabs(filename) or ":" in norm.split("/")[0]:
        raise DataError(f"{what}: filename {filename!r} escapes the data root {root}")
    return root / norm


class Tables:
    """The tables of one nuScenes version folder, as rows and as ``token -> row`` indexes.

    Args:
        rows: ``{table name: list of row dicts}`` for all of :data:`TABLE_NAMES`.
        folder: where they were read from (named in error messages).

    ``tables.get("sample", token, referrer)`` raises :class:`DataError` naming the table, the
    dangling token and the row that referred to it.
    """

    def __init__(self, rows: Mapping[str, list[dict]], folder: Path) -> None:
        self.folder = Path(folder)
        self.rows = dict(rows)
        self._by_token: dict[str, dict[str, dict]] = {}
        for name in TABLE_NAMES:
            index: dict[str, dict] = {}
            for k, row in enumerate(self.rows[name]):
                if not isinstance(row, dict):
                    raise DataError(f"{self.file(name)}: row {k}: expected an object, got {type(row).__name__}")
                missing = [f for f in _REQUIRED[name] if f not in row]
                if missing:
                    raise DataError(f"{self.file(name)}: row {k} (token {row.get('token', '?')!r}): missing field(s) {', '.join(missing)}")
                index[row["token"]] = row
            self._by_token[name] = index

    def file(self, table: str) -> str:
        return str(self.folder / f"{table}.json")

    def get(self, table: str, token: str, referrer: str = "") -> dict:
        """The row of ``table`` with ``token``; a DataError naming both ends of a dangling reference."""
        row = self._by_token[table].get(token)
        if row is None:
            by = f" (referred to by {referrer})" if referrer else ""
            raise DataError(f"{self.file(table)}: no row with token {token!r}{by}")
        return row

    def has(self, table: str, token: str) -> bool:
        return token in self._by_token[table]

    def __len__(self) -> int:
        return sum(len(r) for r in self.rows.values())


def load_tables(folder: str | os.PathLike, names: Iterable[str] = TABLE_NAMES) -> Tables:
    """Read ``<folder>/<table>.json`` for every table, once each.

    Raises:
        DataError: a missing folder or table, invalid JSON, a table that is not a list of rows, a
            row without a required field. The message names the file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"nuScenes version folder not found: {folder}")
    rows: dict[str, list[dict]] = {}
    for name in names:
        path = folder / f"{name}.json"
        try:
            with open(path, "rb") as fh:
                data = json.load(fh)
        except FileNotFoundError:
            raise DataError(f"{path}: table missing (a nuScenes version folder has all of {', '.join(TABLE_NAMES)})") from None
        except json.JSONDecodeError as err:
            raise DataError(f"{path}: malformed JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
        except (OSError, UnicodeDecodeError) as err:
            raise DataError(f"{path}: cannot read: {err}") from None
        if not isinstance(data, list):
            raise DataError(f"{path}: expected a JSON list of rows, got {type(data).__name__}")
        rows[name] = data
    return Tables(rows, folder)
