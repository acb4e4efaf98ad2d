"""Conformance checks for :class:`~vrkit.interfaces.DatasetAdapter` plugins.

Each check builds the adapter (a class with ``example_options()``, or a no-argument factory) and
reads only a few frames (the first and last of a split), so it stays fast on a large data set.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import torch

from vrkit.data.frame import Frame
from vrkit.errors import ConfigError, UnsupportedRigError
from vrkit.testing._base import Check, build, build_failure, fail, plugin_label

__all__ = ["DATASET_CHECKS", "check_dataset_adapter"]


def _subject(plugin: Any) -> str:
    return f"Dataset adapter {plugin_label(plugin)}"


def _make(plugin: Any):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        try:
            return build(plugin)
        except Exception as err:
            raise build_failure(_subject(plugin), err) from err


def _call(plugin: Any, what: str, fn, *args):
    try:
        return fn(*args)
    except Exception as err:
        raise fail(_subject(plugin), what, f"{type(err).__name__}: {err}") from err


def _splits(plugin: Any, data) -> tuple[str, ...]:
    splits = _call(plugin, "list its splits", data.splits)
    if not isinstance(splits, tuple) or not splits or not all(isinstance(s, str) for s in splits):
        raise fail(_subject(plugin), "return a non-empty tuple of split names (str) from splits()", repr(splits))
    return splits


def _frames(plugin: Any, data, split: str, rig=None) -> Sequence:
    frames = _call(plugin, f"return the frames of split {split!r}", data.frames, split, rig)
    if not (hasattr(frames, "__len__") and hasattr(frames, "__getitem__")):
        raise fail(_subject(plugin), "return a sized, indexable sequence from frames()", f"a {type(frames).__name__}")
    if len(frames) == 0:
        raise fail(_subject(plugin), f"return at least one frame for split {split!r}", "an empty sequence")
    return frames


def _read(plugin: Any, frames: Sequence, index: int, split: str) -> Frame:
    frame = _call(plugin, f"read frame {index} of split {split!r}", frames.__getitem__, index)
    if not isinstance(frame, Frame):
        raise fail(_subject(plugin), "return vrkit.data.Frame objects", f"a {type(frame).__name__} at index {index}")
    return frame


def _sample(plugin: Any, data, split: str) -> list[tuple[int, Frame]]:
    frames = _frames(plugin, data, split)
    indices = sorted({0, len(frames) - 1})
    return [(i, _read(plugin, frames, i, split)) for i in indices]


def check_splits(plugin: Any) -> None:
    """``splits()`` is a non-empty tuple of str and every split has frames."""
    data = _make(plugin)
    for split in _splits(plugin, data):
        _frames(plugin, data, split)


def check_frames_valid(plugin: Any) -> None:
    """Frames validate (``Frame`` checks shapes) and their images are floats in [0, 1]."""
    data = _make(plugin)
    for split in _splits(plugin, data):
        for i, frame in _sample(plugin, data, split):
            lo, hi = float(frame.images.min()), float(frame.images.max())
            if not frame.images.is_floating_point() or lo < 0 or hi > 1 or math.isnan(lo + hi):
                raise fail(_subject(plugin), "return float images in [0, 1]", f"{frame.images.dtype} values in [{lo:.3g}, {hi:.3g}] in frame {i} of {split!r}")


def check_source_rig(plugin: Any) -> None:
    """Frames read without a rig are taken with ``source_rig()``."""
    data = _make(plugin)
    source = _call(plugin, "return its source rig", data.source_rig)
    for split in _splits(plugin, data):
        for i, frame in _sample(plugin, data, split):
            if frame.rig != source:
                same_name = " (same name, other cameras)" if frame.rig.name == source.name else ""
                raise fail(_subject(plugin), f"return frames of its source rig {source.name!r} when rig=None", f"rig {frame.rig.name!r}{same_name} in frame {i} of {split!r}")


def check_unknown_split(plugin: Any) -> None:
    """An unknown split is refused with ConfigError (when ``frames()`` is called or first read)."""
    data = _make(plugin)
    should = "refuse an unknown split with vrkit.errors.ConfigError"
    try:
        frames = data.frames("no-such-split")
        len(frames), frames[0]
    except ConfigError:
        return
    except Exception as err:
        raise fail(_subject(plugin), should, f"{type(err).__name__}: {err}") from err
    raise fail(_subject(plugin), should, "no error")


def check_foreign_rig(plugin: Any) -> None:
    """A rig other than the source one is refused (UnsupportedRigError) unless ``renders_any_rig``, then honoured."""
    data = _make(plugin)
    split = _splits(plugin, data)[0]
    source = data.source_rig()
    cam = source.cameras[0]
    width, height = max(2 * (cam.width // 4), 8), max(2 * (cam.height // 4), 8)
    foreign = source.perturb(pitch=math.radians(3.0), height=0.1).resized(width, height)
    if not getattr(data, "renders_any_rig", False):
        should = "refuse a foreign rig with vrkit.errors.UnsupportedRigError (it does not set renders_any_rig)"
        try:
            data.frames(split, foreign)[0]
        except UnsupportedRigError:
            return
        except Exception as err:
            raise fail(_subject(plugin), should, f"{type(err).__name__}: {err}") from err
        raise fail(_subject(plugin), should, "no error")
    frames = _frames(plugin, data, split, foreign)
    frame = _read(plugin, frames, 0, split)
    if frame.rig != foreign:
        raise fail(_subject(plugin), f"render frames of the requested rig {foreign.name!r} (renders_any_rig)", f"rig {frame.rig.name!r}")
    if frame.image_size != (width, height):
        raise fail(_subject(plugin), f"render {width}x{height} images for a rig of that size", "{}x{}".format(*frame.image_size))


def check_neighbours(plugin: Any) -> None:
    """``neighbours`` maps int offsets to valid indices of the same sequence, other than the frame itself."""
    data = _make(plugin)
    for split in _splits(plugin, data):
        frames = _frames(plugin, data, split)
        for i, frame in _sample(plugin, data, split):
            for offset, index in dict(frame.neighbours).items():
                if not isinstance(offset, int) or not isinstance(index, int) or not 0 <= index < len(frames) or index == i:
                    raise fail(_subject(plugin), f"give neighbours as {{int offset: index in [0, {len(frames)})}}", f"{offset!r}: {index!r} in frame {i} of {split!r}")


def check_deterministic_reads(plugin: Any) -> None:
    """Reading the same index twice (even from a new instance) gives equal images and boxes."""
    first = _make(plugin)
    split = _splits(plugin, first)[0]
    reads = [_read(plugin, _frames(plugin, data, split), 0, split) for data in (first, first, _make(plugin))]
    a = reads[0]
    for b in reads[1:]:
        same = (
            torch.equal(a.images, b.images)
            and len(a.boxes) == len(b.boxes)
            and torch.equal(a.boxes.center, b.boxes.center)
            and torch.equal(a.boxes.size, b.boxes.size)
            and a.boxes.category == b.boxes.category
        )
        if not same:
            raise fail(_subject(plugin), "return equal frames when the same index is read twice", f"different images or boxes for frame 0 of {split!r}")


def check_boxes_finite(plugin: Any) -> None:
    """Box centres, sizes, rotations and visibilities are finite."""
    data = _make(plugin)
    for split in _splits(plugin, data):
        for i, frame in _sample(plugin, data, split):
            b = frame.boxes
            if not all(torch.isfinite(t).all() for t in (b.center, b.size, b.rotation, b.visibility)):
                raise fail(_subject(plugin), "return finite boxes", f"NaN or infinity in frame {i} of {split!r}")


#: ``frames()`` may take this long before it counts as doing the reading itself, when it also
#: takes longer than :data:`EAGER_READS` frame reads (generous: an index may be built there).
EAGER_SECONDS = 1.0
EAGER_READS = 5


def check_lazy_frames(plugin: Any) -> None:
    """``frames()`` returns a lazy sequence: it reads no frame itself (``frame()`` is not called
    until an index is read) and takes no longer than a few reads of one frame."""
    data = _make(plugin)
    split = _splits(plugin, data)[0]
    calls = []
    original = getattr(data, "frame", None)  # the usual reader behind frames(); not part of the interface

    def counting(*args, **kwargs):
        calls.append(args)
        return original(*args, **kwargs)

    if callable(original):
        data.frame = counting  # an instance attribute: what frames() binds, if it reads through frame()
    try:
        start = time.perf_counter()
        frames = _frames(plugin, data, split)
        listing = time.perf_counter() - start
        read_calls = len(calls)
        start = time.perf_counter()
        _read(plugin, frames, 0, split)
        one_read = time.perf_counter() - start
    finally:
        if callable(original):
            del data.frame
    if read_calls:
        raise fail(_subject(plugin), "return frames lazily (frames() reads nothing; a frame is read when indexed, "
                   "e.g. with vrkit.LazyFrames)", f"frames() called frame() {read_calls} times")
    if listing > EAGER_SECONDS and listing > EAGER_READS * one_read:
        raise fail(_subject(plugin), "return frames lazily (frames() reads nothing; a frame is read when indexed)",
                   f"frames() took {listing:.2f} s, {listing / max(one_read, 1e-9):.0f} times one frame's read")


def check_intrinsics_fit_images(plugin: Any) -> None:
    """Every camera's principal point lies inside its images, and the rig's image size is the images' size."""
    data = _make(plugin)
    for split in _splits(plugin, data):
        for i, frame in _sample(plugin, data, split):
            h, w = frame.images.shape[-2:]
            for cam in frame.rig.cameras:
                if (cam.width, cam.height) != (w, h):
                    raise fail(_subject(plugin), f"describe {w}x{h} images with cameras of that size",
                               f"camera {cam.name} of {cam.width}x{cam.height} in frame {i} of {split!r}")
                cx, cy = float(cam.model.cx), float(cam.model.cy)
                if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
                    raise fail(_subject(plugin), f"give intrinsics of the {w}x{h} images it returns (principal point "
                               "inside the image; scale them with the images)",
                               f"camera {cam.name} with principal point ({cx:.1f}, {cy:.1f}) in frame {i} of {split!r}")


DATASET_CHECKS: tuple[Check, ...] = tuple(
    Check(f.__name__, f, "datasets")
    for f in (
        check_splits,
        check_lazy_frames,
        check_frames_valid,
        check_intrinsics_fit_images,
        check_source_rig,
        check_unknown_split,
        check_foreign_rig,
        check_neighbours,
        check_deterministic_reads,
        check_boxes_finite,
    )
)


def check_dataset_adapter(factory: Any) -> None:
    """Run every dataset-adapter check on ``factory``; raise :class:`ConformanceError` on the first failure.

    Example:
        >>> from vrkit.testing import BoringDataset
        >>> check_dataset_adapter(BoringDataset)
    """
    for check in DATASET_CHECKS:
        check(factory)
