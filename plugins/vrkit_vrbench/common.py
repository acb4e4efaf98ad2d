"""Pieces both layouts share: lazy frame lists, image reading, and the released BEV labels."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np
import torch

from vrkit.data.bev import BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.data.labels import LabelDefinition
from vrkit.data.sequence import LazyFrames
from vrkit.errors import DataError

__all__ = ["FrameEntry", "FrameList", "read_image", "image_size", "released_bev", "neighbour_map", "MISSING_LABELS",
           "RELEASED"]

#: The released loaders' labels as a label definition: every kept box, rounded vertices filled.
RELEASED = LabelDefinition("released", fill="vertices")

#: What to do with a frame whose labels are absent: refuse, leave it out, or treat it as empty.
MISSING_LABELS = ("error", "skip", "empty")


@dataclass(frozen=True)
class FrameEntry:
    """Everything needed to read one frame, without reading it.

    ``group`` names the episode (CARLA) or session (DRIVE Sim) folder the frame belongs to;
    ``labels`` is what the layout's reader needs to find the boxes.
    """

    token: str
    group: str
    index: int
    images: tuple[Path, ...]
    labels: Any
    rig: Any
    neighbours: Mapping[int, int] = field(default_factory=dict)


class FrameList(LazyFrames):
    """A lazy sequence of frames: ``len`` and indexing are cheap, ``[i]`` reads frame i.

    Args:
        entries: one :class:`FrameEntry` per frame.
        read: turns an entry into a :class:`~vrkit.data.Frame` (reads images and labels).
    """

    def __init__(self, entries: Sequence[FrameEntry], read: Callable[[FrameEntry], Frame]):
        self.entries = tuple(entries)
        super().__init__(len(self.entries), functools.partial(_read_entry, self.entries, read))


def _read_entry(entries: tuple[FrameEntry, ...], read: Callable[[FrameEntry], Frame], index: int) -> Frame:
    return read(entries[index])


def neighbour_map(indices: Sequence[int], start: int) -> list[dict[int, int]]:
    """``{-1: i-1, +1: i+1}`` for frames whose file numbers are consecutive.

    ``indices`` are the sorted file numbers of one episode, ``start`` the position of its first
    frame in the whole frame list.
    """
    out = []
    for k, idx in enumerate(indices):
        nb = {}
        if k > 0 and indices[k - 1] == idx - 1:
            nb[-1] = start + k - 1
        if k + 1 < len(indices) and indices[k + 1] == idx + 1:
            nb[1] = start + k + 1
        out.append(nb)
    return out


def read_image(path: Path) -> torch.Tensor:
    """``[3, H, W]`` float32 RGB in [0, 1] from a JPEG or PNG file (8 or 16 bits)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if img is None:
        raise DataError(f"{path}: cannot read the image (missing or not a JPEG/PNG file)")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    rgb = np.ascontiguousarray(img[..., ::-1])
    return torch.from_numpy(rgb.astype(np.float32)).permute(2, 0, 1).div_(scale)


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image file."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"{path}: cannot read the image (missing or not a JPEG/PNG file)")
    return int(img.shape[1]), int(img.shape[0])


def released_bev(boxes: Boxes3D, grid: BEVGrid) -> torch.Tensor:
    """The BEV label the paper's loaders made: box bottoms filled with rounded vertices.

    Both released loaders (CARLA and DRIVE Sim) take the four bottom corners of every kept box,
    map each to the cell index ``round((p - min) / resolution)`` and fill the polygon with
    ``cv2.fillPoly``, boundary included. A vertex on a cell edge thus lands on a cell centre, so a
    released label is about half a cell larger towards +x and +y than the box; vrkit's own
    :meth:`BEVGrid.rasterize` (what training and evaluation use by default) marks the cells whose centre
    is inside the footprint instead. This function reproduces the released labels, to compare
    with published numbers; the adapter's ``bev: released`` trains and scores on them
    (:data:`RELEASED`, ``fill="vertices"`` of :class:`~vrkit.data.LabelDefinition`).

    Returns:
        ``[C, X, Y]`` float32 in {0, 1}, channels as ``grid.classes``.

    Example:
        >>> grid = BEVGrid(x=(0.0, 50.0), y=(-25.0, 25.0), resolution=0.5)
        >>> box = Boxes3D.from_yaw([[12.0, 0.0, 0.8]], [[4.0, 2.0, 1.6]], [0.0], ["vehicle.car"])
        >>> int(released_bev(box, grid).sum()), int(grid.rasterize(box).sum())
        (45, 32)
    """
    return RELEASED.labels(grid, boxes)
