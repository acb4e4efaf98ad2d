"""The bird's-eye-view grid and the rasterisation of boxes onto it."""

from __future__ import annotations

import fnmatch
import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import torch

from vrkit.data.boxes import Boxes3D
from vrkit.errors import ConfigError, ShapeError

__all__ = ["BEVGrid", "DEFAULT_CLASSES"]

#: Every nuScenes-style vehicle category (LSS's definition of "vehicle").
DEFAULT_CLASSES: Mapping[str, tuple[str, ...]] = {"vehicle": ("vehicle.*",)}


@dataclass(frozen=True)
class BEVGrid:
    """A metric grid on the ground plane of the ego frame, with the classes it segments.

    Convention:
        Tensors on the grid are ``[C, X, Y]``: index ``i`` runs forward along ego x, ``j`` runs
        left along ego y. Cell ``(i, j)`` has its centre at
        ``(x_min + (i + 0.5) * resolution, y_min + (j + 0.5) * resolution)``.
        ``classes`` maps a channel name to shell patterns matched against box categories
        (``"vehicle.*"``); channel order is the mapping's order.

    Example:
        >>> grid = BEVGrid(x=(0.0, 50.0), y=(-25.0, 25.0), resolution=0.5)
        >>> grid.shape
        (1, 100, 100)
    """

    x: tuple[float, float] = (-50.0, 50.0)
    y: tuple[float, float] = (-50.0, 50.0)
    resolution: float = 0.5
    classes: Mapping[str, tuple[str, ...]] = field(default_factory=lambda: dict(DEFAULT_CLASSES))

    def __post_init__(self) -> None:
        object.__setattr__(self, "x", tuple(float(v) for v in self.x))
        object.__setattr__(self, "y", tuple(float(v) for v in self.y))
        object.__setattr__(self, "classes", {str(k): tuple(v) for k, v in dict(self.classes).items()})
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ConfigError(f"expected a positive resolution in metres, got {self.resolution}", key="grid.resolution")
        for axis in ("x", "y"):
            lo, hi = getattr(self, axis)
            if len(getattr(self, axis)) != 2 or not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
                raise ConfigError(f"expected [min, max] with min < max, got {[lo, hi]}", key=f"grid.{axis}")
            cells = (hi - lo) / self.resolution
            if abs(cells - round(cells)) > 1e-6:
                raise ConfigError(
                    f"the extent {hi - lo} m is not a whole number of {self.resolution} m cells", key=f"grid.{axis}"
                )
        if not self.classes:
            raise ConfigError("expected at least one class", key="grid.classes")

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, X, Y)``."""
        nx = round((self.x[1] - self.x[0]) / self.resolution)
        ny = round((self.y[1] - self.y[0]) / self.resolution)
        return (len(self.classes), nx, ny)

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.classes)

    def cell_centers(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """Centres of all cells in the ego frame, ``[X, Y, 2]`` (x, y)."""
        _, nx, ny = self.shape
        xs = self.x[0] + (torch.arange(nx, dtype=dtype) + 0.5) * self.resolution
        ys = self.y[0] + (torch.arange(ny, dtype=dtype) + 0.5) * self.resolution
        return torch.stack(torch.meshgrid(xs, ys, indexing="ij"), -1)

    def cell_index(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Cell indices ``(i, j)`` of ego points ``xy [..., 2]`` and whether each lies on the grid."""
        _, nx, ny = self.shape
        i = torch.floor((xy[..., 0] - self.x[0]) / self.resolution).long()
        j = torch.floor((xy[..., 1] - self.y[0]) / self.resolution).long()
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        return i, j, inside

    def class_of(self, category: str) -> int | None:
        """Channel index of a box category, or ``None`` when no channel claims it."""
        for c, patterns in enumerate(self.classes.values()):
            if any(fnmatch.fnmatchcase(category, p) for p in patterns):
                return c
        return None

    def rasterize(self, boxes: Boxes3D, min_visibility: float = 0.0, values: torch.Tensor | None = None) -> torch.Tensor:
        """Mark the cells whose centre lies inside a box's footprint, ``[C, X, Y]`` float32 in {0, 1}.

        The footprint is the box's vertical projection onto the ground (its rectangle for an
        upright box, the convex hull of its corners for a tilted one); a centre on the boundary
        counts as inside. Boxes with ``visibility < min_visibility`` are left out. With
        ``values [M]``, a cell holds the largest value of the boxes covering it instead of 1
        (e.g. ``values=boxes.visibility``), 0 where none does.
        """
        weights = np.ones(len(boxes), dtype=np.float32) if values is None else np.asarray(values, dtype=np.float32).reshape(-1)
        if len(weights) != len(boxes):
            raise ShapeError(f"rasterize: expected one value per box ({len(boxes)}), got {len(weights)}")
        c_total, nx, ny = self.shape
        # numpy, not torch, per box: training re-rasterises rotated boxes every sample, and a
        # torch slice assignment costs more than the box's whole footprint test.
        out = np.zeros(self.shape, dtype=np.float32)
        if len(boxes) == 0:
            return torch.from_numpy(out)
        corners = boxes.corners()[..., :2].numpy()
        visibility = boxes.visibility.numpy()
        res, x0, y0 = self.resolution, self.x[0], self.y[0]
        # The footprint's bounding rectangle is the corners': boxes off the grid skip the hull.
        los, his = corners.min(1), corners.max(1)
        on_grid = (his[:, 0] >= self.x[0]) & (los[:, 0] <= self.x[1]) & (his[:, 1] >= self.y[0]) & (los[:, 1] <= self.y[1])
        channel: dict[str, int | None] = {}
        for k in np.flatnonzero(on_grid):
            cat = boxes.category[k]
            if cat not in channel:
                channel[cat] = self.class_of(cat)
            c = channel[cat]
            if c is None or float(visibility[k]) < min_visibility:
                continue
            lo, hi = los[k], his[k]
            # Only cells whose centres can fall in the footprint's bounding rectangle.
            i0 = max(int(math.ceil((lo[0] - x0) / res - 0.5)), 0)
            i1 = min(int(math.floor((hi[0] - x0) / res - 0.5)), nx - 1)
            j0 = max(int(math.ceil((lo[1] - y0) / res - 0.5)), 0)
            j1 = min(int(math.floor((hi[1] - y0) / res - 0.5)), ny - 1)
            if i0 > i1 or j0 > j1:
                continue
            ci = x0 + (np.arange(i0, i1 + 1) + 0.5) * res
            cj = y0 + (np.arange(j0, j1 + 1) + 0.5) * res
            px, py = np.meshgrid(ci, cj, indexing="ij")
            inside = _inside_convex(_convex_hull(corners[k]), px, py)
            cells = out[c, i0 : i1 + 1, j0 : j1 + 1]
            np.maximum(cells, inside.astype(np.float32) * weights[k], out=cells)
        return torch.from_numpy(out)

    def to_dict(self) -> dict:
        return {"x": list(self.x), "y": list(self.y), "resolution": self.resolution, "classes": {k: list(v) for k, v in self.classes.items()}}

    @classmethod
    def from_dict(cls, data: Mapping) -> "BEVGrid":
        return cls(
            x=tuple(data.get("x", cls.x)),
            y=tuple(data.get("y", cls.y)),
            resolution=float(data.get("resolution", cls.resolution)),
            classes=data.get("classes", DEFAULT_CLASSES),
        )


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of 2D points (Andrew's monotone chain)."""
    pts = sorted(map(tuple, np.round(points, 12).tolist()))  # Python floats: the same values, cheaper to compare
    if len(pts) <= 2:
        return np.asarray(pts)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1])


def _inside_convex(hull: np.ndarray, px: np.ndarray, py: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Points (px, py) inside or on a counter-clockwise convex polygon."""
    if len(hull) == 0:
        return np.ones(px.shape, dtype=bool)
    a = hull[:, :, None, None]  # every edge at once: [E, 2, 1, 1] against [h, w]
    edge = np.roll(hull, -1, axis=0)[:, :, None, None] - a
    scale = np.maximum(np.hypot(edge[:, 0], edge[:, 1]), 1.0)
    return (edge[:, 0] * (py - a[:, 1]) - edge[:, 1] * (px - a[:, 0]) >= -eps * scale).all(0)
