"""The calibration and BEV conventions of the official LSS and CVT codes, against vrkit's.

vrkit feeds every BEV model ``intrinsics [..., 3, 3]`` of the images as given and ``sensor_to_ego``
``extrinsics [..., 4, 4]``, and reads logits ``[C, X, Y]`` (``i`` forward, ``j`` left). The
published codes differ, and this module is the one place that converts:

- **LSS** (Philion & Fidler) takes ``rots, trans`` (camera-to-ego rotation and translation), the
  ``intrins`` of the *original* image, and the augmentation that made the network's input from it
  as ``post_rots`` (3x3, the 2x2 scale-rotation in its top-left corner) and ``post_trans`` (pixels):
  ``pixel_in = post_rots @ pixel_original + post_trans``. Its BEV output is already ``[C, X, Y]``
  with x forward and y left, on cells from ``xbound`` and ``ybound``.
- **CVT** (Zhou & Kraehenbuehl) takes the intrinsics of its (resized, cropped) input and
  ``extrinsics`` from ego to camera. Its BEV image's rows run backward (row 0 is the far front)
  and its columns run right (column 0 is the far left), set by its "view matrix".

Camera frames are OpenCV's (x right, y down, z forward) in all three, and ego frames are x forward,
y left, z up. Every function works on any leading batch dimensions.

Example:
    >>> import torch
    >>> K = torch.tensor([[200.0, 0, 176], [0, 200, 64], [0, 0, 1]])
    >>> K2, E2 = from_lss_calibration(torch.eye(3), torch.zeros(3), K, torch.eye(3), torch.zeros(3))
    >>> bool(torch.equal(K2, K)), E2[3].tolist()
    (True, [0.0, 0.0, 0.0, 1.0])
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from vrkit.geometry.transforms import invert_transform, make_transform

if TYPE_CHECKING:
    from vrkit.data.bev import BEVGrid

__all__ = [
    "from_lss_calibration",
    "to_lss_calibration",
    "from_cvt_calibration",
    "to_cvt_calibration",
    "cvt_view_matrix",
    "cvt_bev_to_vrkit",
    "vrkit_bev_to_cvt",
]


def from_lss_calibration(
    rots: torch.Tensor, trans: torch.Tensor, intrins: torch.Tensor, post_rots: torch.Tensor | None = None, post_trans: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """vrkit's ``(intrinsics, extrinsics)`` from LSS's five calibration tensors.

    Args:
        rots: ``[..., 3, 3]`` camera-to-ego rotations; trans: ``[..., 3]`` camera positions (ego).
        intrins: ``[..., 3, 3]`` intrinsics of the original images.
        post_rots: ``[..., 3, 3]`` image augmentation (default identity); post_trans: ``[..., 3]``
            its translation in pixels (default zero).

    Returns:
        ``intrinsics = A @ intrins`` with ``A = [[post_rots[:2, :2], post_trans[:2]], [0, 0, 1]]``
        (the pinhole of the augmented image: the same rays through the same input pixels), and
        ``extrinsics = [[rots, trans], [0, 0, 0, 1]]`` (``sensor_to_ego``).
    """
    K = intrins
    if post_rots is not None or post_trans is not None:
        A = torch.eye(3, dtype=intrins.dtype, device=intrins.device).expand(*intrins.shape[:-2], 3, 3).clone()
        if post_rots is not None:
            A[..., :2, :2] = post_rots[..., :2, :2]
        if post_trans is not None:
            A[..., :2, 2] = post_trans[..., :2]
        K = A @ intrins
    return K, make_transform(rots, trans)


def to_lss_calibration(intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> dict[str, torch.Tensor]:
    """LSS's ``rots, trans, intrins, post_rots, post_trans`` for vrkit's calibration.

    vrkit's intrinsics already describe the network's input, so the augmentation is the identity.
    """
    lead = intrinsics.shape[:-2]
    eye = torch.eye(3, dtype=intrinsics.dtype, device=intrinsics.device).expand(*lead, 3, 3).clone()
    return {
        "rots": extrinsics[..., :3, :3].clone(),
        "trans": extrinsics[..., :3, 3].clone(),
        "intrins": intrinsics.clone(),
        "post_rots": eye,
        "post_trans": torch.zeros(*lead, 3, dtype=intrinsics.dtype, device=intrinsics.device),
    }


def from_cvt_calibration(intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """vrkit's ``(intrinsics, sensor_to_ego)`` from CVT's intrinsics and ego-to-camera ``extrinsics``."""
    return intrinsics, invert_transform(extrinsics)


def to_cvt_calibration(intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """CVT's ``(intrinsics, extrinsics)``: the extrinsics turned into ego-to-camera."""
    return intrinsics, invert_transform(extrinsics)


def cvt_view_matrix(grid: "BEVGrid") -> list[list[float]]:
    """CVT's 3x3 view matrix for a vrkit grid: ego ``(x, y, 1)`` to BEV pixel ``(column, row, 1)``.

    ``column = (y_max - y) / resolution``, ``row = (x_max - x) / resolution``. For vrkit's default
    grid (+-50 m at 0.5 m) this is CVT's ``[[0, -2, 100], [-2, 0, 100], [0, 0, 1]]``.
    """
    s = 1.0 / grid.resolution
    return [[0.0, -s, grid.y[1] * s], [-s, 0.0, grid.x[1] * s], [0.0, 0.0, 1.0]]


def cvt_bev_to_vrkit(bev: torch.Tensor) -> torch.Tensor:
    """A CVT BEV image ``[..., rows, columns]`` as vrkit's ``[..., X, Y]``: both axes reversed."""
    return bev.flip(-2, -1)


def vrkit_bev_to_cvt(bev: torch.Tensor) -> torch.Tensor:
    """vrkit's ``[..., X, Y]`` as a CVT BEV image ``[..., rows, columns]`` (the inverse of :func:`cvt_bev_to_vrkit`)."""
    return bev.flip(-2, -1)
