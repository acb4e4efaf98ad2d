"""A data set's label definition: which of a frame's boxes are labelled, and how a box fills cells.

Data sets disagree on both. nuScenes code bases differ on what a vehicle is (LSS: every
``vehicle.*``; CVT: no emergency vehicles, and only boxes at least 40 % visible); the paper's
benchmark filled each box's rounded bottom corners instead of the cells whose centres it covers.
An adapter states its definition as a :class:`LabelDefinition` (plain data), so the runner
rasterises exactly that on the recipe's grid and keys prepared labels by it: two definitions
never share a cached label set.

Example:
    >>> from vrkit.data import BEVGrid, Boxes3D
    >>> grid = BEVGrid(x=(0.0, 50.0), y=(-25.0, 25.0), resolution=0.5)
    >>> box = Boxes3D.from_yaw([[12.0, 0.0, 0.8]], [[4.0, 2.0, 1.6]], [0.0], ["vehicle.car"])
    >>> int(LabelDefinition().labels(grid, box).sum()), int(LabelDefinition(fill="vertices").labels(grid, box).sum())
    (32, 45)
"""

from __future__ import annotations

import fnmatch
import math
from dataclasses import dataclass
from typing import Any, Mapping

import cv2
import numpy as np
import torch

from vrkit.data.bev import BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.errors import ConfigError

__all__ = ["LabelDefinition", "FILLS"]

#: How a box becomes cells: ``centres``, the cells whose centre lies in its footprint
#: (:meth:`BEVGrid.rasterize`); ``vertices``, its bottom corners rounded to cell indices and the
#: polygon filled boundary included (``cv2.fillPoly``), as the paper's released loaders did.
FILLS = ("centres", "vertices")


def _patterns(value: Any, what: str) -> tuple[str, ...]:
    if isinstance(value, str) or not all(isinstance(p, str) for p in value):
        raise ConfigError(f"expected a list of category patterns, got {value!r}", key=what)
    return tuple(value)


@dataclass(frozen=True)
class LabelDefinition:
    """Which boxes of a frame are labelled and how each fills the grid.

    The definition rules on the categories matching ``scope``: of those, a box is labelled when
    ``keep`` matches its category and its visibility is at least ``min_visibility``. Boxes of
    other categories are labelled unfiltered. Either way the grid's ``classes`` then decide each
    labelled box's channel (or none).

    Args:
        name: what to call it in messages (``lss``, ``cvt``, ``released``).
        scope: shell patterns of the categories the definition decides on.
        keep: shell patterns, of the categories in scope, that are labelled.
        min_visibility: boxes in scope less visible than this are not labelled.
        fill: one of :data:`FILLS`.

    The default labels every box by cell centres: what :meth:`BEVGrid.rasterize` does.
    """

    name: str = "boxes"
    scope: tuple[str, ...] = ("*",)
    keep: tuple[str, ...] = ("*",)
    min_visibility: float = 0.0
    fill: str = "centres"

    def __post_init__(self) -> None:
        object.__setattr__(self, "scope", _patterns(self.scope, "scope"))
        object.__setattr__(self, "keep", _patterns(self.keep, "keep"))
        object.__setattr__(self, "min_visibility", float(self.min_visibility))
        if not (math.isfinite(self.min_visibility) and 0.0 <= self.min_visibility <= 1.0):
            raise ConfigError(f"expected a visible fraction in [0, 1], got {self.min_visibility}", key="min_visibility")
        if self.fill not in FILLS:
            raise ConfigError(f"unknown fill {self.fill!r}; expected one of {', '.join(FILLS)}", key="fill")

    def counts(self, category: str, visibility: float) -> bool:
        """Whether a box of ``category`` and ``visibility`` is labelled."""
        if not any(fnmatch.fnmatchcase(category, p) for p in self.scope):
            return True
        # As BEVGrid.rasterize's filter: only a lower visibility leaves a box out.
        return not visibility < self.min_visibility and any(fnmatch.fnmatchcase(category, p) for p in self.keep)

    def select(self, boxes: Boxes3D) -> Boxes3D:
        """The boxes that are labelled."""
        if self.keep == ("*",) and self.min_visibility == 0.0:  # every box: the common case, every sample
            return boxes
        mask = [self.counts(c, float(v)) for c, v in zip(boxes.category, boxes.visibility.tolist())]
        return boxes if all(mask) else boxes.select(mask)

    def labels(self, grid: BEVGrid, boxes: Boxes3D) -> torch.Tensor:
        """``[C, X, Y]`` float32 in {0, 1}: the labels of ``boxes`` (ego frame) on ``grid``."""
        return self.labels_and_visibility(grid, boxes)[0]

    def labels_and_visibility(self, grid: BEVGrid, boxes: Boxes3D) -> tuple[torch.Tensor, torch.Tensor]:
        """``(labels, visibility)``, both ``[C, X, Y]`` float32: the labels, and for each labelled
        cell the largest visibility of the labelled boxes covering it (0 elsewhere)."""
        kept = self.select(boxes)
        # A cell's largest 1 + visibility is 0 off every box, so one pass gives both maps.
        values = kept.visibility.float() + 1.0
        both = grid.rasterize(kept, values=values) if self.fill == "centres" else _fill_vertices(grid, kept, values)
        return (both > 0).to(torch.float32), (both - 1.0).clamp_min(0.0)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "scope": list(self.scope), "keep": list(self.keep),
                "min_visibility": self.min_visibility, "fill": self.fill}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "LabelDefinition":
        default = cls()
        return cls(name=str(data.get("name", default.name)), scope=tuple(data.get("scope", default.scope)),
                   keep=tuple(data.get("keep", default.keep)), min_visibility=float(data.get("min_visibility", 0.0)),
                   fill=str(data.get("fill", default.fill)))


def _fill_vertices(grid: BEVGrid, boxes: Boxes3D, values: torch.Tensor) -> torch.Tensor:
    """Each box's bottom corners at cell index ``round((p - min) / resolution)``, the polygon
    filled boundary included; a cell holds the largest value of the boxes covering it."""
    _, nx, ny = grid.shape
    out = np.zeros(grid.shape, dtype=np.float32)
    if len(boxes):
        bottoms = boxes.corners()[:, :4, :2].numpy()
        lo = np.array([grid.x[0], grid.y[0]])
        for k in range(len(boxes)):
            c = grid.class_of(boxes.category[k])
            if c is None:
                continue
            pts = np.round((bottoms[k] - lo) / grid.resolution).astype(np.int32)
            i0, j0 = max(int(pts[:, 0].min()), 0), max(int(pts[:, 1].min()), 0)
            i1, j1 = min(int(pts[:, 0].max()), nx - 1), min(int(pts[:, 1].max()), ny - 1)
            if i0 > i1 or j0 > j1:
                continue
            window = np.zeros((i1 - i0 + 1, j1 - j0 + 1), dtype=np.uint8)
            # fillPoly takes (column, row) = (j, i): the labels are indexed [x_index, y_index].
            cv2.fillPoly(window, [np.ascontiguousarray((pts - [i0, j0])[:, ::-1], dtype=np.int32)], 1)
            cells = out[c, i0 : i1 + 1, j0 : j1 + 1]
            np.maximum(cells, window * np.float32(float(values[k])), out=cells)
    return torch.from_numpy(out)
