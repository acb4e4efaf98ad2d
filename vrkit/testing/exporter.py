"""Conformance checks for :class:`~vrkit.interfaces.Exporter` plugins.

Each check exports two frames of :class:`~vrkit.testing.boring.BoringDataset` to a temporary
folder, so it costs milliseconds for any sensible format.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from vrkit.errors import VrkitError
from vrkit.testing._base import Check, build, build_failure, fail, plugin_label

__all__ = ["EXPORTER_CHECKS", "check_exporter"]


def _subject(plugin: Any) -> str:
    return f"Exporter {plugin_label(plugin)}"


def _splits():
    from vrkit.testing.boring import BoringDataset

    return {"train": BoringDataset(num_frames=2).frames("train")}


def _make(plugin: Any):
    try:
        return build(plugin)
    except Exception as err:
        raise build_failure(_subject(plugin), err) from err


def _export(plugin: Any, out: Path, **kwargs: Any) -> Path:
    exporter = _make(plugin)
    try:
        return exporter.export(_splits(), out, **kwargs)
    except Exception as err:
        raise fail(_subject(plugin), "export two frames of BoringDataset", f"{type(err).__name__}: {err}") from err


def check_writes_folder(plugin: Any) -> None:
    """Exporting writes a non-empty folder at ``out`` and leaves no temporary siblings behind."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        _export(plugin, out)
        if not out.is_dir() or not any(out.iterdir()):
            raise fail(_subject(plugin), f"write a non-empty folder at {out.name!r}", "no such folder or an empty one")
        extra = sorted(p.name for p in Path(tmp).iterdir() if p.name != "out")
        if extra:
            raise fail(_subject(plugin), "write atomically (temporary folder renamed to out)", f"left {extra} beside it")


def check_refuses_existing(plugin: Any) -> None:
    """An existing ``out`` is refused with a VrkitError unless ``overwrite=True``, and kept intact."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        out.mkdir()
        (out / "keep.txt").write_text("mine")
        should = "refuse an existing output folder with a vrkit.errors.VrkitError"
        try:
            _make(plugin).export(_splits(), out)
        except VrkitError:
            pass
        except Exception as err:
            raise fail(_subject(plugin), should, f"{type(err).__name__}: {err}") from err
        else:
            raise fail(_subject(plugin), should, "no error")
        if (out / "keep.txt").read_text() != "mine":
            raise fail(_subject(plugin), "leave a refused output folder untouched", "its files changed")
        _export(plugin, out, overwrite=True)
        if (out / "keep.txt").exists():
            raise fail(_subject(plugin), "replace the output folder when overwrite=True", "old files are still there")


EXPORTER_CHECKS: tuple[Check, ...] = tuple(Check(f.__name__, f, "exporters") for f in (check_writes_folder, check_refuses_existing))


def check_exporter(factory: Any) -> None:
    """Run every exporter check on ``factory``; raise :class:`ConformanceError` on the first failure."""
    for check in EXPORTER_CHECKS:
        check(factory)
