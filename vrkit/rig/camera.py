"""One camera: image size, projection model and pose on the vehicle."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import torch

from vrkit.errors import RigError
from vrkit.geometry.transforms import (
    OPENCV_TO_EGO,
    invert_transform,
    is_rotation,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    rotation_x,
    rotation_z,
)
from vrkit.rig import _parse
from vrkit.rig.models import CameraModel, FThetaModel, PinholeModel, _models_close, model_from_dict

__all__ = ["CameraSpec", "perturb_pose", "yaw_pitch_roll", "MAX_IMAGE_PIXELS", "image_size_problem"]

#: Pixels per camera image beyond which vrkit refuses a size up front (an 8K frame is 33 M).
MAX_IMAGE_PIXELS = 64_000_000


def image_size_problem(width: int, height: int) -> str | None:
    """Why a ``width x height`` image cannot fit in memory (with the estimate), or None when it can."""
    pixels = int(width) * int(height)
    if pixels <= MAX_IMAGE_PIXELS:
        return None
    gib = pixels * 3 * 4 / 2**30  # one float32 RGB image
    return f"{pixels / 1e6:.0f} M pixels per image ({gib:.0f} GiB as float RGB); vrkit takes at most {MAX_IMAGE_PIXELS / 1e6:.0f} M"


def perturb_pose(
    sensor_to_ego: np.ndarray,
    yaw: float = 0.0,
    pitch: float = 0.0,
    roll: float = 0.0,
    height: float = 0.0,
    depth: float = 0.0,
    lateral: float = 0.0,
) -> np.ndarray:
    """Apply viewpoint deltas to a camera pose, about the camera's own optical centre.

    Convention:
        With ``R`` the camera-to-ego rotation (columns: camera right, down, forward in ego),
        ``R' = Rz(yaw) @ R @ Rx(pitch) @ Rz(roll)``: yaw turns about the *ego* z axis (+ turns
        left), pitch about the camera's own right axis (+ looks up: the optical axis gains ego +z),
        roll about the camera's (pitched) forward axis (+ lowers its right side, right-hand rule).
        Yaw commutes with pitch and roll; pitch is applied before roll. The optical centre moves only
        by the translation deltas, in the ego frame: ``+height`` up (z), ``+depth`` forward (x),
        ``+lateral`` left (y). Angles in radians, distances in metres.
    """
    pose = np.asarray(sensor_to_ego, dtype=np.float64)
    # Right-hand turns about the camera's +x (right) and +z (forward): in OpenCV axes (y down) the
    # first tips the optical axis up, the second takes the right axis (x) towards down (y).
    R = rotation_z(float(yaw)) @ pose[:3, :3] @ rotation_x(float(pitch)) @ rotation_z(float(roll))
    t = pose[:3, 3] + np.array([float(depth), float(lateral), float(height)])
    return make_transform(R, t)


def yaw_pitch_roll(sensor_to_ego: np.ndarray) -> tuple[float, float, float]:
    """Yaw, pitch and roll (radians) of a camera pose, relative to a level camera looking along ego +x.

    The inverse of :func:`perturb_pose` applied to ``OPENCV_TO_EGO``: yaw is the heading of the
    optical axis (+ left), pitch its elevation (+ up), roll the turn about it (+ right side down).
    """
    R = np.asarray(sensor_to_ego, dtype=np.float64)[:3, :3]
    f = R[:, 2]
    yaw = math.atan2(f[1], f[0])
    pitch = math.asin(max(-1.0, min(1.0, f[2])))
    level = rotation_z(yaw) @ OPENCV_TO_EGO @ rotation_x(pitch)
    M = level.T @ R
    return yaw, pitch, math.atan2(M[1, 0], M[0, 0])


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """A camera of a rig: name, image size, projection model and ``sensor_to_ego`` pose.

    Args:
        name: unique within its rig, e.g. ``"CAM_FRONT"``.
        width, height: image size in pixels.
        model: :class:`PinholeModel` or :class:`FThetaModel`.
        sensor_to_ego: 4x4 rigid transform, ``p_ego = R p_cam + t`` with the camera in OpenCV axes.

    Convention:
        Pixel ``(col, row)`` has its centre at ``uv = (col, row)`` (OpenCV); the image covers
        ``u in [-0.5, width - 0.5)``, ``v in [-0.5, height - 0.5)``. Depth is z in the camera
        frame (along the optical axis), as in ``Frame.depth``. Equality is by value, to 1e-12
        (rig files store rotations as quaternions and angles in degrees); the hash uses the name,
        size and model kind only, so equal cameras always hash equal.

    Example:
        >>> cam = CameraSpec("front", 200, 100, PinholeModel(100.0, 100.0, 99.5, 49.5), np.eye(4))
        >>> cam.intrinsics[0, 0], cam.resized(100, 50).intrinsics[0, 0]
        (np.float64(100.0), np.float64(50.0))
    """

    name: str
    width: int
    height: int
    model: CameraModel
    sensor_to_ego: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise RigError(f"camera name must be a non-empty string, got {self.name!r}")
        where = f"camera {self.name}"
        for attr in ("width", "height"):
            value = getattr(self, attr)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise RigError(f"{where}: {attr} must be a positive integer, got {value!r}")
            object.__setattr__(self, attr, int(value))
        if not isinstance(self.model, (PinholeModel, FThetaModel)):
            raise RigError(f"{where}: model must be a PinholeModel or FThetaModel, got {type(self.model).__name__}")
        pose = np.array(self.sensor_to_ego, dtype=np.float64)
        if pose.shape != (4, 4):
            raise RigError(f"{where}: sensor_to_ego must be 4x4, got shape {list(pose.shape)}")
        if not np.all(np.isfinite(pose)):
            raise RigError(f"{where}: sensor_to_ego has non-finite values")
        if not np.array_equal(pose[3], [0.0, 0.0, 0.0, 1.0]):
            raise RigError(f"{where}: sensor_to_ego bottom row must be [0, 0, 0, 1], got {pose[3].tolist()}")
        if not is_rotation(pose[:3, :3]):
            raise RigError(f"{where}: sensor_to_ego rotation is not orthonormal with determinant +1")
        pose.setflags(write=False)
        object.__setattr__(self, "sensor_to_ego", pose)

    # -- value semantics ------------------------------------------------------------------------

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraSpec):
            return NotImplemented
        return (
            (self.name, self.width, self.height) == (other.name, other.width, other.height)
            and _models_close(self.model, other.model)
            and bool(np.allclose(self.sensor_to_ego, other.sensor_to_ego, rtol=0.0, atol=1e-12))
        )

    def __hash__(self) -> int:
        return hash((self.name, self.width, self.height, self.model.kind))

    # -- geometry -------------------------------------------------------------------------------

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 ``K`` (float64) of a pinhole camera.

        Raises:
            RigError: for an f-theta camera, which has no ``K``; rectify it first.
        """
        if not isinstance(self.model, PinholeModel):
            raise RigError(
                f"camera {self.name}: a {self.model.kind} camera has no pinhole intrinsics; "
                "rectify it first (vrkit.rig.rectification_maps)"
            )
        return self.model.matrix

    @property
    def ego_to_sensor(self) -> np.ndarray:
        return invert_transform(self.sensor_to_ego)

    @property
    def position(self) -> np.ndarray:
        """Optical centre in the ego frame, ``[3]``."""
        return self.sensor_to_ego[:3, 3].copy()

    @property
    def optical_axis(self) -> np.ndarray:
        """Unit viewing direction (camera +z) in the ego frame, ``[3]``."""
        return self.sensor_to_ego[:3, 2].copy()

    @property
    def yaw_pitch_roll(self) -> tuple[float, float, float]:
        """Yaw, pitch, roll in radians relative to a level forward camera (see :func:`yaw_pitch_roll`)."""
        return yaw_pitch_roll(self.sensor_to_ego)

    def _pose_tensors(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pose = torch.tensor(self.sensor_to_ego, dtype=like.dtype, device=like.device)  # copies: the array is read-only
        return pose[:3, :3], pose[:3, 3]

    def project_ego(self, points_ego: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Project ego-frame points ``[..., 3]``.

        Returns:
            ``uv [..., 2]``, ``depth [...]`` (camera z) and ``visible [...]`` (in the model's field
            of view and inside the image, ``-0.5 <= u < width - 0.5`` and likewise for v).
        """
        R, t = self._pose_tensors(points_ego)
        points_cam = (points_ego - t) @ R  # R^T (p - t), batched as row vectors
        uv, in_front = self.model.project(points_cam)
        u, v = uv.unbind(-1)
        inside = (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)
        return uv, points_cam[..., 2], in_front & inside

    def unproject_ego(self, uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Ego-frame points ``[..., 3]`` at pixels ``uv [..., 2]`` and camera-z ``depth [...]``.

        For an f-theta camera wider than 180 degrees, rays at or past 90 degrees from the axis have
        no point at positive z and give non-finite results.
        """
        rays = self.model.unproject(uv)
        points_cam = rays * (depth / rays[..., 2]).unsqueeze(-1)
        R, t = self._pose_tensors(points_cam)
        return points_cam @ R.T + t

    def rays_ego(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rays through pixels ``uv [..., 2]``: ``origins [..., 3]`` (the optical centre) and unit
        ``directions [..., 3]``, both in the ego frame."""
        rays = self.model.unproject(uv)
        R, t = self._pose_tensors(rays)
        directions = rays @ R.T
        return t.expand_as(directions), directions

    def pixel_grid(self, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
        """Pixel centres ``[height, width, 2]``: ``grid[row, col] == (col, row)`` (OpenCV convention)."""
        v, u = torch.meshgrid(
            torch.arange(self.height, dtype=dtype, device=device),
            torch.arange(self.width, dtype=dtype, device=device),
            indexing="ij",
        )
        return torch.stack([u, v], -1)

    def fov_mask(self, device: torch.device | str | None = None) -> torch.Tensor:
        """``[height, width]`` bool: pixels inside the lens' field of view (all True for a pinhole)."""
        if isinstance(self.model, PinholeModel):
            return torch.ones(self.height, self.width, dtype=torch.bool, device=device)
        uv = self.pixel_grid(torch.float64, device)
        r = (uv - torch.tensor([self.model.cx, self.model.cy], dtype=torch.float64, device=device)).norm(dim=-1)
        return r <= self.model.max_radius

    # -- derived cameras ------------------------------------------------------------------------

    def resized(self, width: int, height: int) -> "CameraSpec":
        """The camera after resizing its images to ``width x height`` (intrinsics follow; see
        :meth:`PinholeModel.scaled`). An f-theta camera accepts sizes whose two scale factors agree
        to within one pixel over the image, and uses their mean."""
        sx, sy = width / self.width, height / self.height
        if isinstance(self.model, FThetaModel):
            if abs(sx - sy) * max(width, height) > 1.0:
                raise RigError(
                    f"camera {self.name}: an f-theta camera must keep its aspect ratio when resized; "
                    f"{self.width}x{self.height} -> {width}x{height} scales x by {sx:.4g} and y by {sy:.4g}"
                )
            sx = sy = (sx + sy) / 2
        return CameraSpec(self.name, width, height, self.model.scaled(sx, sy), self.sensor_to_ego)

    def cropped(self, left: int, top: int, width: int, height: int) -> "CameraSpec":
        """The camera seeing the ``width x height`` window whose top-left pixel is ``(left, top)``."""
        return CameraSpec(self.name, width, height, self.model.shifted(left, top), self.sensor_to_ego)

    def with_pose(self, sensor_to_ego: np.ndarray) -> "CameraSpec":
        return CameraSpec(self.name, self.width, self.height, self.model, sensor_to_ego)

    def with_model(self, model: CameraModel, width: int | None = None, height: int | None = None) -> "CameraSpec":
        return CameraSpec(self.name, width or self.width, height or self.height, model, self.sensor_to_ego)

    def renamed(self, name: str) -> "CameraSpec":
        return CameraSpec(name, self.width, self.height, self.model, self.sensor_to_ego)

    def perturbed(
        self,
        yaw: float = 0.0,
        pitch: float = 0.0,
        roll: float = 0.0,
        height: float = 0.0,
        depth: float = 0.0,
        lateral: float = 0.0,
    ) -> "CameraSpec":
        """The camera moved by viewpoint deltas (radians, metres); see :func:`perturb_pose`."""
        pose = perturb_pose(self.sensor_to_ego, yaw, pitch, roll, height, depth, lateral)
        return self.with_pose(pose)

    # -- files ----------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The rig-file form: model kind, intrinsics, and the pose as translation + quaternion (w, x, y, z)."""
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "model": self.model.kind,
            "intrinsics": self.model.to_dict(),
            "sensor_to_ego": {
                "translation": [float(v) for v in self.sensor_to_ego[:3, 3]],
                "rotation": [float(v) for v in matrix_to_quaternion(self.sensor_to_ego[:3, :3])],
            },
        }

    @classmethod
    def from_dict(cls, d: Mapping, *, file: str | None = None, key: str | None = None) -> "CameraSpec":
        d = _parse.mapping(d, file=file, key=key)
        keys = ("name", "width", "height", "model", "intrinsics", "sensor_to_ego")
        _parse.check_keys(d, allowed=keys, required=keys, file=file, key=key)
        name = _parse.string(d["name"], file=file, key=_parse.join(key, "name"))
        width = _parse.integer(d["width"], file=file, key=_parse.join(key, "width"), positive=True)
        height = _parse.integer(d["height"], file=file, key=_parse.join(key, "height"), positive=True)
        model = model_from_dict(d["model"], d["intrinsics"], file=file, key=_parse.join(key, "intrinsics"))
        pose = _pose_from_dict(d["sensor_to_ego"], file=file, key=_parse.join(key, "sensor_to_ego"))
        try:
            return cls(name, width, height, model, pose)
        except RigError as err:
            raise RigError(err.message, file=file, key=key) from None


def _pose_from_dict(d: Any, *, file: str | None, key: str) -> np.ndarray:
    if isinstance(d, (list, tuple)):  # the bare 4x4 rows ``vrkit rig show --json`` prints
        d = {"matrix": d}
    d = _parse.mapping(d, file=file, key=key, what="a mapping with translation and rotation, or matrix")
    if "matrix" in d:
        _parse.check_keys(d, allowed=("matrix",), file=file, key=key)
        rows = d["matrix"]
        if isinstance(rows, (str, bytes, Mapping)) or not hasattr(rows, "__iter__") or len(rows) != 4:
            raise RigError("expected a 4x4 matrix (4 rows of 4 numbers)", file=file, key=_parse.join(key, "matrix"))
        mat = np.array(
            [_parse.numbers(r, length=4, file=file, key=_parse.join(_parse.join(key, "matrix"), i)) for i, r in enumerate(rows)]
        )
    else:
        _parse.check_keys(d, allowed=("translation", "rotation", "matrix"), required=("translation", "rotation"), file=file, key=key)
        t = np.array(_parse.numbers(d["translation"], length=3, file=file, key=_parse.join(key, "translation")))
        q = np.array(_parse.numbers(d["rotation"], length=4, file=file, key=_parse.join(key, "rotation")))
        if not np.linalg.norm(q) > 1e-6:
            raise RigError("rotation quaternion (w, x, y, z) must be non-zero", file=file, key=_parse.join(key, "rotation"))
        mat = make_transform(quaternion_to_matrix(q), t)
    if not np.array_equal(mat[3], [0.0, 0.0, 0.0, 1.0]):
        raise RigError(f"bottom row must be [0, 0, 0, 1], got {mat[3].tolist()}", file=file, key=key)
    if not is_rotation(mat[:3, :3]):
        raise RigError("rotation is not orthonormal with determinant +1", file=file, key=key)
    return mat
