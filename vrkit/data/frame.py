"""A frame: what one rig saw at one instant, and what is known about it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Mapping

import numpy as np
import torch

from vrkit._checks import check_shape
from vrkit.data.boxes import Boxes3D
from vrkit.errors import ShapeError

if TYPE_CHECKING:
    from vrkit.rig import RigSpec

__all__ = ["Frame"]


@dataclass(frozen=True)
class Frame:
    """Images from every camera of ``rig`` at one time, with labels and optional sensor data.

    Convention:
        ``images [N, 3, H, W]`` float in [0, 1], cameras in ``rig.cameras`` order, all of one size.
        ``boxes`` are in the ego frame at this instant. ``ego_pose`` is ``world_T_ego`` (4x4).
        Optional per-camera maps are ``[N, 1, H, W]``: ``depth`` (dense, metres along the optical
        axis, 0 where unknown), ``lidar_depth`` (sparse, same convention), ``semantics`` and
        ``instances`` (int64 ids, 0 for none), ``valid`` (bool, False where a pixel has no content,
        e.g. outside the source view after view synthesis). ``lidar_points [P, 3]`` are in the ego
        frame. ``neighbours`` maps a time offset (-1, +1, ...) to the index of that frame in the
        same sequence, so temporal training can fetch it; ``token`` identifies the frame.
    """

    images: torch.Tensor
    rig: "RigSpec"
    boxes: Boxes3D = field(default_factory=Boxes3D.empty)
    ego_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    scene: str = ""
    timestamp: float = 0.0
    token: str = ""
    depth: torch.Tensor | None = None
    lidar_depth: torch.Tensor | None = None
    lidar_points: torch.Tensor | None = None
    semantics: torch.Tensor | None = None
    instances: torch.Tensor | None = None
    valid: torch.Tensor | None = None
    neighbours: Mapping[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"frame {self.token or self.scene or '?'}"
        cams = self.rig.cameras
        dims = check_shape(self.images, [len(cams), 3, "H", "W"], f"{where}: images")
        if not self.images.is_floating_point():
            raise ShapeError(f"{where}: images: expected floats in [0, 1], got {self.images.dtype}")
        for cam in cams:
            if (cam.height, cam.width) != (dims["H"], dims["W"]):
                raise ShapeError(
                    f"{where}: images are {dims['W']}x{dims['H']} but camera {cam.name} is {cam.width}x{cam.height}"
                )
        for name in ("depth", "lidar_depth", "semantics", "instances", "valid"):
            value = getattr(self, name)
            if value is not None:
                check_shape(value, [len(cams), 1, dims["H"], dims["W"]], f"{where}: {name}")
        if self.valid is not None and self.valid.dtype != torch.bool:
            raise ShapeError(f"{where}: valid: expected a bool mask, got {self.valid.dtype}")
        if self.lidar_points is not None:
            check_shape(self.lidar_points, ["P", 3], f"{where}: lidar_points")
        pose = np.asarray(self.ego_pose, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ShapeError(f"{where}: ego_pose: expected a 4x4 matrix, got shape {list(pose.shape)}")
        object.__setattr__(self, "ego_pose", pose)

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` of every image in the frame."""
        return int(self.images.shape[-1]), int(self.images.shape[-2])

    def replace(self, **changes) -> "Frame":
        """A copy with some fields changed (validated like a new frame)."""
        return dataclasses.replace(self, **changes)
