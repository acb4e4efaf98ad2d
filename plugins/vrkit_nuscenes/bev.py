"""What counts as a "vehicle" in BEV labels: LSS's definition and CVT's, as named presets.

The two reference repositories disagree (``shared/notes/formats_and_apis.md`` §2):

- ``lss``: every ``vehicle.*`` category, emergency vehicles included, no visibility filter.
- ``cvt``: car, truck, bus (bendy and rigid), trailer, construction, motorcycle and bicycle
  (no emergency vehicles), and only objects at least 40 % visible (visibility token >= 2).

Each is a :class:`~vrkit.data.LabelDefinition` (:attr:`VehicleDefinition.labels`) that rules on
``vehicle.*`` boxes only: the adapter's ``bev`` option picks it, and the runner labels the
recipe's grid with it (the grid's classes still name the channels). CVT itself masks the less
visible objects out of both prediction and label; :class:`vrkit.training.BEVTask`'s
``min_visibility`` does the same at evaluation, while :func:`bev_labels` simply leaves them out
of the label.

Both repositories put the BEV frame on the ego pose of LIDAR_TOP; the adapter's ``ego_frame``
option says which pose it uses.

Example:
    >>> grid = bev_grid("cvt")
    >>> grid.class_of("vehicle.emergency.police") is None, grid.class_of("vehicle.bus.rigid")
    (True, 0)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch

from vrkit.data.bev import BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.data.labels import LabelDefinition
from vrkit.errors import ConfigError

__all__ = ["VehicleDefinition", "VEHICLE_DEFINITIONS", "DEFAULT_DEFINITION", "vehicle_definition", "bev_grid", "bev_labels"]


@dataclass(frozen=True)
class VehicleDefinition:
    """A named BEV vehicle definition: category patterns and a minimum visible fraction."""

    name: str
    classes: Mapping[str, tuple[str, ...]]
    min_visibility: float
    description: str = ""

    @property
    def labels(self) -> LabelDefinition:
        """The definition as the runner applies it: of the ``vehicle.*`` boxes, those its patterns
        name and at least ``min_visibility`` visible; other categories are not its business."""
        keep = tuple(dict.fromkeys(p for patterns in self.classes.values() for p in patterns))
        return LabelDefinition(self.name, scope=("vehicle.*",), keep=keep, min_visibility=self.min_visibility)


VEHICLE_DEFINITIONS: dict[str, VehicleDefinition] = {
    "lss": VehicleDefinition("lss", {"vehicle": ("vehicle.*",)}, 0.0, "every vehicle.* category, no visibility filter (Lift-Splat-Shoot)"),
    "cvt": VehicleDefinition(
        "cvt",
        {
            "vehicle": (
                "vehicle.car",
                "vehicle.truck",
                "vehicle.bus.*",
                "vehicle.trailer",
                "vehicle.construction",
                "vehicle.motorcycle",
                "vehicle.bicycle",
            )
        },
        0.4,
        "vehicles without emergency vehicles, at least 40% visible (Cross-View Transformers)",
    ),
}

#: The definition a data set uses unless its ``bev`` option names another.
DEFAULT_DEFINITION = "lss"


def vehicle_definition(name: str | VehicleDefinition) -> VehicleDefinition:
    """The preset ``"lss"`` or ``"cvt"`` (a :class:`VehicleDefinition` passes through)."""
    if isinstance(name, VehicleDefinition):
        return name
    if name not in VEHICLE_DEFINITIONS:
        raise ConfigError(f"unknown vehicle definition {name!r}; expected one of {', '.join(VEHICLE_DEFINITIONS)}", key="bev")
    return VEHICLE_DEFINITIONS[name]


def bev_grid(definition: str | VehicleDefinition = "lss", x=(-50.0, 50.0), y=(-50.0, 50.0), resolution: float = 0.5) -> BEVGrid:
    """A grid whose classes are the definition's (default: the LSS/CVT 100 m x 100 m, 0.5 m grid)."""
    return BEVGrid(x=x, y=y, resolution=resolution, classes=dict(vehicle_definition(definition).classes))


def bev_labels(boxes: Boxes3D, grid: BEVGrid, definition: str | VehicleDefinition = "lss") -> torch.Tensor:
    """``[C, X, Y]`` labels of ``boxes`` (ego frame) on ``grid``: the vehicles the definition counts.

    The grid's class patterns name the channels; :func:`bev_grid` gives the definition's own.
    """
    return vehicle_definition(definition).labels.labels(grid, boxes)
