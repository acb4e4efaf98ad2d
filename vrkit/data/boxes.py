"""Oriented 3D boxes: the labels every BEV task is rasterised from."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from vrkit.errors import ShapeError
from vrkit.geometry.transforms import rotation_z

__all__ = ["Boxes3D"]


@dataclass(frozen=True)
class Boxes3D:
    """M oriented boxes in one frame (vrkit uses the ego frame for labels).

    Convention:
        ``center [M, 3]`` is the box centre, ``size [M, 3]`` is (length, width, height) along the
        box's own x, y, z axes (not nuScenes' w, l, h), ``rotation [M, 3, 3]`` maps box axes to
        the frame's axes. ``category`` holds nuScenes-style names (``vehicle.car``),
        ``instance [M]`` ids stable over time, ``visibility [M]`` the visible fraction in [0, 1]
        (1 where unknown). All float tensors are float64 on the CPU: labels are data, not
        activations.
    """

    center: torch.Tensor
    size: torch.Tensor
    rotation: torch.Tensor
    category: tuple[str, ...] = ()
    instance: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))
    visibility: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.float64))

    def __post_init__(self) -> None:
        m = self.center.shape[0] if self.center.ndim == 2 else -1
        expected = {"center": (m, 3), "size": (m, 3), "rotation": (m, 3, 3)}
        for name, shape in expected.items():
            value = getattr(self, name)
            if m < 0 or tuple(value.shape) != shape:
                raise ShapeError(f"Boxes3D.{name}: expected shape {list(shape)}, got {list(value.shape)}")
        if len(self.category) != m:
            raise ShapeError(f"Boxes3D.category: expected {m} names, got {len(self.category)}")
        if self.instance.numel() == 0 and m:
            object.__setattr__(self, "instance", torch.arange(m))
        if self.visibility.numel() == 0 and m:
            object.__setattr__(self, "visibility", torch.ones(m, dtype=torch.float64))
        for name in ("instance", "visibility"):
            if tuple(getattr(self, name).shape) != (m,):
                raise ShapeError(f"Boxes3D.{name}: expected shape [{m}], got {list(getattr(self, name).shape)}")
        if not (torch.isfinite(self.center).all() and torch.isfinite(self.size).all()):
            raise ShapeError("Boxes3D: center and size must be finite")
        if (self.size <= 0).any():
            raise ShapeError("Boxes3D.size: every length, width and height must be > 0")

    @classmethod
    def empty(cls) -> "Boxes3D":
        z = torch.zeros(0, 3, dtype=torch.float64)
        return cls(z, z.clone(), torch.zeros(0, 3, 3, dtype=torch.float64))

    @classmethod
    def from_yaw(
        cls,
        center: Sequence[Sequence[float]] | np.ndarray | torch.Tensor,
        size: Sequence[Sequence[float]] | np.ndarray | torch.Tensor,
        yaw: Sequence[float] | np.ndarray | torch.Tensor,
        category: Sequence[str],
        instance: Sequence[int] | None = None,
        visibility: Sequence[float] | None = None,
    ) -> "Boxes3D":
        """Boxes standing upright, turned by ``yaw`` (rad, + counter-clockwise seen from above).

        Example:
            >>> b = Boxes3D.from_yaw([[10.0, 0.0, 0.8]], [[4.5, 1.9, 1.6]], [0.0], ["vehicle.car"])
            >>> len(b)
            1
        """
        as_t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64)).reshape(-1, 3)
        yaw_t = torch.as_tensor(np.asarray(yaw, dtype=np.float64)).reshape(-1)
        return cls(
            center=as_t(center),
            size=as_t(size),
            rotation=rotation_z(yaw_t),
            category=tuple(category),
            instance=torch.as_tensor(instance, dtype=torch.long) if instance is not None else torch.zeros(0, dtype=torch.long),
            visibility=(
                torch.as_tensor(visibility, dtype=torch.float64) if visibility is not None else torch.zeros(0, dtype=torch.float64)
            ),
        )

    def __len__(self) -> int:
        return int(self.center.shape[0])

    @property
    def yaw(self) -> torch.Tensor:
        """Heading of each box's x axis in the frame's xy plane, ``[M]`` (rad)."""
        return torch.atan2(self.rotation[:, 1, 0], self.rotation[:, 0, 0])

    def corners(self) -> torch.Tensor:
        """The eight corners ``[M, 8, 3]``; bottom four first, counter-clockwise from +x +y."""
        signs = torch.tensor(
            [[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]],
            dtype=self.center.dtype,
        )
        local = 0.5 * signs[None] * self.size[:, None, :]
        return local @ self.rotation.transpose(-1, -2) + self.center[:, None, :]

    def transform(self, a_T_b: np.ndarray | torch.Tensor) -> "Boxes3D":
        """The same boxes expressed in frame a, given ``a_T_b`` (4x4) from their current frame b."""
        T = torch.as_tensor(np.asarray(a_T_b, dtype=np.float64))
        R, t = T[:3, :3], T[:3, 3]
        return Boxes3D(
            center=self.center @ R.T + t,
            size=self.size,
            rotation=R @ self.rotation,
            category=self.category,
            instance=self.instance,
            visibility=self.visibility,
        )

    def select(self, mask: torch.Tensor | Sequence[bool]) -> "Boxes3D":
        """The boxes where ``mask`` (``[M]`` bool) is true."""
        mask = torch.as_tensor(mask, dtype=torch.bool)
        idx = torch.nonzero(mask).reshape(-1)
        return Boxes3D(
            center=self.center[idx],
            size=self.size[idx],
            rotation=self.rotation[idx],
            category=tuple(self.category[i] for i in idx.tolist()),
            instance=self.instance[idx],
            visibility=self.visibility[idx],
        )
