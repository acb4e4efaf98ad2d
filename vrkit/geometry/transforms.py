"""Rigid transforms, rotations and quaternions, for numpy arrays and torch tensors alike.

Convention:
    A transform named ``a_T_b`` is a 4x4 matrix mapping points from frame ``b`` to frame ``a``:
    ``p_a = a_T_b @ p_b`` (column vectors). ``sensor_to_ego`` is ``ego_T_sensor``.
    Quaternions are ``(w, x, y, z)``, as in nuScenes. Angles are radians.
    Every function is batched over leading dimensions and, for torch input, differentiable and
    device-preserving. Inputs are not checked for orthonormality here (see ``is_rotation``).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)

__all__ = [
    "rotation_x",
    "rotation_y",
    "rotation_z",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "make_transform",
    "invert_transform",
    "transform_points",
    "is_rotation",
    "OPENCV_TO_EGO",
]

#: Rotation taking OpenCV camera axes (x right, y down, z forward) to ego axes (x forward,
#: y left, z up) for a camera that looks straight ahead: columns are the camera axes in ego.
OPENCV_TO_EGO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _lib(x):
    return torch if isinstance(x, torch.Tensor) else np


def _as_array(angle):
    return angle if isinstance(angle, (np.ndarray, torch.Tensor)) else np.asarray(angle, dtype=np.float64)


def _axis_rotation(angle, i: int, j: int):
    """Rotation by ``angle`` in the (i, j) plane, right-handed about the remaining axis."""
    angle = _as_array(angle)
    lib = _lib(angle)
    c, s = lib.cos(angle), lib.sin(angle)
    one, zero = lib.ones_like(c), lib.zeros_like(c)
    rows = [[one, zero, zero], [zero, one, zero], [zero, zero, one]]
    rows[i][i], rows[i][j], rows[j][i], rows[j][j] = c, -s, s, c
    stacked = [lib.stack(r, -1) for r in rows]
    return lib.stack(stacked, -2)


def rotation_x(angle):
    """Right-handed rotation about x by ``angle`` (rad). ``[...] -> [..., 3, 3]``."""
    return _axis_rotation(angle, 1, 2)


def rotation_y(angle):
    """Right-handed rotation about y by ``angle`` (rad). ``[...] -> [..., 3, 3]``."""
    return _axis_rotation(angle, 2, 0)


def rotation_z(angle):
    """Right-handed rotation about z by ``angle`` (rad). ``[...] -> [..., 3, 3]``.

    Example:
        >>> import numpy as np
        >>> np.round(rotation_z(np.pi / 2) @ np.array([1.0, 0.0, 0.0]), 6)
        array([0., 1., 0.])
    """
    return _axis_rotation(angle, 0, 1)


def quaternion_to_matrix(q: Array) -> Array:
    """Unit quaternion ``(w, x, y, z)`` ``[..., 4]`` to a rotation matrix ``[..., 3, 3]``.

    The quaternion is normalised first, so a slightly denormalised one from a file is fine.
    """
    lib = _lib(q)
    norm = (q * q).sum(-1, keepdims=True) ** 0.5 if lib is np else q.norm(dim=-1, keepdim=True)
    w, x, y, z = (q / norm)[..., 0], (q / norm)[..., 1], (q / norm)[..., 2], (q / norm)[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return lib.stack([lib.stack(r, -1) for r in rows], -2)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrix ``[..., 3, 3]`` to a unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    numpy only: it is used to write files (nuScenes tables, rig YAML), not inside models.
    """
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for k, m in enumerate(flat):
        # Shepperd's method: pick the largest diagonal term to stay numerically stable.
        tr = np.trace(m)
        if tr > 0:
            s = math.sqrt(tr + 1.0) * 2
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif m[1, 1] > m[2, 2]:
            s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        out[k] = -q if q[0] < 0 else q
    return out.reshape(R.shape[:-2] + (4,))


def make_transform(R: Array, t: Array) -> Array:
    """Build ``[..., 4, 4]`` from a rotation ``[..., 3, 3]`` and a translation ``[..., 3]``."""
    lib = _lib(R)
    top = lib.cat([R, t[..., :, None]], -1) if lib is torch else np.concatenate([R, t[..., :, None]], -1)
    bottom = lib.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return lib.cat([top, bottom], -2) if lib is torch else np.concatenate([top, bottom], -2)


def invert_transform(a_T_b: Array) -> Array:
    """Invert a rigid transform exactly (``R^T``, ``-R^T t``) instead of a general inverse."""
    R, t = a_T_b[..., :3, :3], a_T_b[..., :3, 3]
    Rt = R.transpose(-1, -2) if isinstance(R, torch.Tensor) else np.swapaxes(R, -1, -2)
    return make_transform(Rt, -(Rt @ t[..., :, None])[..., 0])


def transform_points(a_T_b: Array, points_b: Array) -> Array:
    """Apply ``a_T_b [..., 4, 4]`` to points ``[..., P, 3]`` giving ``[..., P, 3]`` in frame a."""
    R, t = a_T_b[..., :3, :3], a_T_b[..., :3, 3]
    Rt = R.transpose(-1, -2) if isinstance(R, torch.Tensor) else np.swapaxes(R, -1, -2)
    return points_b @ Rt + t[..., None, :]


def is_rotation(R: np.ndarray, atol: float = 1e-6) -> bool:
    """True when ``R`` is a proper rotation: orthonormal with determinant +1."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or not np.all(np.isfinite(R)):
        return False
    eye = np.swapaxes(R, -1, -2) @ R
    return bool(np.allclose(eye, np.eye(3), atol=atol) and np.allclose(np.linalg.det(R), 1.0, atol=atol))
