"""Rectification: resample any camera's images into an ideal pinhole with the same pose.

The paper trains BEV models on f-theta (120 degree) images rectified to a 50 degree pinhole; this
module builds the sampling maps once per camera and applies them to batches of images.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch
import torch.nn.functional as F

from vrkit._checks import check_floating
from vrkit.errors import RigError, ShapeError
from vrkit.rig.camera import CameraSpec
from vrkit.rig.models import PinholeModel

__all__ = ["rectification_maps", "rectify", "OUTSIDE"]

#: Map value for target pixels whose ray the source camera does not see: two pixels outside the
#: image, so bilinear sampling (cv2, kornia, :func:`rectify`) reads only the zero border.
OUTSIDE = -2.0


def rectification_maps(
    camera: CameraSpec, fov_deg: float, width: int | None = None, height: int | None = None
) -> tuple[CameraSpec, np.ndarray, np.ndarray]:
    """The pinhole camera a rectified image comes from, and the maps that make it.

    Args:
        camera: the source camera (f-theta or pinhole).
        fov_deg: horizontal field of view of the pinhole target, in degrees (0, 180).
        width, height: target size; default the source size.

    Returns:
        ``(target, map_x, map_y)``: ``target`` has the source's name and pose, ``fx = fy =
        (W / 2) / tan(fov / 2)``, ``cx = W / 2``, ``cy = H / 2``; ``map_x``, ``map_y`` are
        ``[H, W]`` float32 source pixel coordinates of each target pixel, for
        ``cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR)`` or
        ``kornia.geometry.transform.remap(img, map_x, map_y, normalized_coordinates=False)``.
        Target pixels outside the source's field of view map to :data:`OUTSIDE`.

    Convention:
        Pixel centres are at integer coordinates, so the geometric image centre is
        ``((W - 1) / 2, (H - 1) / 2)``; the principal point ``(W / 2, H / 2)`` lies half a pixel
        right of and below it. That is the principal point the DRIVE Sim rectification of the
        paper's data uses (``cx = W / 2``). The images do not line up with the release's
        rectified ones pixel for pixel: an independent comparison measured an offset of 0.375 px,
        whose cause (the two codes' pixel-centre conventions on the f-theta side, most likely)
        is not resolved here.
    """
    if isinstance(fov_deg, bool) or not (isinstance(fov_deg, numbers.Real) and 0 < fov_deg < 180):
        raise RigError(f"camera {camera.name}: rectified field of view must be in (0, 180) degrees, got {fov_deg!r}")
    W = int(width or camera.width)
    H = int(height or camera.height)
    if W <= 0 or H <= 0:
        raise RigError(f"camera {camera.name}: rectified size must be positive, got {W}x{H}")
    f = (W / 2) / math.tan(math.radians(float(fov_deg)) / 2)
    target = CameraSpec(camera.name, W, H, PinholeModel(f, f, W / 2, H / 2), camera.sensor_to_ego)
    # Same pose: a ray in the target camera frame is the same ray in the source camera frame.
    rays = target.model.unproject(target.pixel_grid(torch.float64))
    uv, seen = camera.model.project(rays)
    uv = torch.where(seen.unsqueeze(-1), uv, torch.full_like(uv, OUTSIDE))
    map_xy = uv.numpy().astype(np.float32)
    return target, np.ascontiguousarray(map_xy[..., 0]), np.ascontiguousarray(map_xy[..., 1])


def rectify(
    images: torch.Tensor, map_x: np.ndarray | torch.Tensor, map_y: np.ndarray | torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resample images with maps from :func:`rectification_maps` (bilinear, zero outside).

    Args:
        images: ``[..., C, H_src, W_src]`` floats.
        map_x, map_y: ``[H, W]`` source pixel coordinates (numpy or torch).

    Returns:
        ``images [..., C, H, W]`` (same dtype and device) and ``valid [..., 1, H, W]`` bool, True
        where the sample lies within the source image (``0 <= x <= W_src - 1``, likewise y,
        to 1e-3 px).
        Matches ``kornia.geometry.transform.remap(..., align_corners=True)`` and, to cv2's 1/32
        pixel interpolation precision, ``cv2.remap(..., cv2.INTER_LINEAR)``.
    """
    if not isinstance(images, torch.Tensor) or images.ndim < 3:
        raise ShapeError(f"images: expected a tensor of shape [..., C, H, W], got {getattr(images, 'shape', type(images))}")
    check_floating(images, "images")
    mx = torch.as_tensor(map_x, dtype=images.dtype, device=images.device)
    my = torch.as_tensor(map_y, dtype=images.dtype, device=images.device)
    if mx.ndim != 2 or mx.shape != my.shape:
        raise ShapeError(f"map_x, map_y: expected two [H, W] maps of one shape, got {list(mx.shape)} and {list(my.shape)}")
    lead, (C, Hs, Ws) = images.shape[:-3], images.shape[-3:]
    H, W = mx.shape
    # align_corners=True puts -1 / +1 on the centres of the first / last pixel: pixel x -> 2x/(W-1) - 1.
    grid = torch.stack([2 * mx / max(Ws - 1, 1) - 1, 2 * my / max(Hs - 1, 1) - 1], -1)
    flat = images.reshape(-1, C, Hs, Ws)
    out = F.grid_sample(flat, grid.expand(flat.shape[0], H, W, 2), mode="bilinear", padding_mode="zeros", align_corners=True)
    tol = 1e-3  # pixels: round-off on an edge pixel must not invalidate it
    valid = (mx >= -tol) & (mx <= Ws - 1 + tol) & (my >= -tol) & (my <= Hs - 1 + tol)
    return out.reshape(*lead, C, H, W), valid.expand(*lead, 1, H, W).clone()
