"""Augmentations that keep images, calibration and labels consistent.

Two kinds:

- :class:`ImageAugmentation`, LSS-style: per camera a random resize, crop and small in-plane
  rotation, folded into the intrinsics as a 3x3 pixel transform ``A`` (``K' = A K``), and per
  sample a horizontal flip, which mirrors the world (labels and extrinsics), not the camera.
- :class:`ExtrinsicAugmentation`, the paper's "Extr. Aug." baseline: the whole rig and the 3D
  boxes are rotated together by random angles, and the labels re-rasterised.

Convention:
    Pixel centres are at integer coordinates (OpenCV), so resizing by ``s`` maps
    ``u -> (u + 0.5) s - 0.5``. A flip maps ``u -> W - 1 - u``. Flipping every image of a sample
    is the same as viewing the world mirrored in the ego x-z plane (``y -> -y``): with
    ``M = diag(1, -1, 1)`` and ``F = diag(-1, 1, 1)`` (camera x), the extrinsics become
    ``M E F`` (a proper rotation again), the intrinsics ``Fl A K F`` (``fx`` stays positive) and
    every box is mirrored (``y -> -y``, rotation ``M R M``), so labels are re-rasterised from
    the mirrored boxes on any grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import torch

from vrkit.data.boxes import Boxes3D
from vrkit.errors import ConfigError
from vrkit.geometry.transforms import make_transform, rotation_x, rotation_y, rotation_z

__all__ = [
    "ImageAugmentation",
    "ExtrinsicAugmentation",
    "resize_crop_matrix",
    "flip_matrix",
    "warp_images",
    "mirror_boxes",
    "MIRROR_EGO",
    "MIRROR_CAMERA",
]

#: Mirror in the ego x-z plane (y -> -y), 4x4.
MIRROR_EGO = np.diag([1.0, -1.0, 1.0, 1.0])
#: Mirror of the camera's x axis (OpenCV: right -> left), 4x4.
MIRROR_CAMERA = np.diag([-1.0, 1.0, 1.0, 1.0])


def resize_crop_matrix(scale: tuple[float, float], offset: tuple[float, float] = (0.0, 0.0), angle: float = 0.0, out_size: tuple[int, int] | None = None) -> np.ndarray:
    """The 3x3 pixel transform of resizing by ``scale``, cropping at ``offset``, rotating by ``angle``.

    Args:
        scale: ``(sx, sy)`` resize factors.
        offset: ``(left, top)`` of the crop window in the resized image (negative: padding).
        angle: in-plane rotation (rad, counter-clockwise on screen) about the output's centre.
        out_size: ``(W, H)`` of the output, needed when ``angle != 0``.

    Returns:
        ``A`` with ``[u', v', 1] = A [u, v, 1]`` mapping input to output pixels; ``K' = A K``.
    """
    sx, sy = scale
    A = np.array([[sx, 0.0, 0.5 * sx - 0.5 - offset[0]], [0.0, sy, 0.5 * sy - 0.5 - offset[1]], [0.0, 0.0, 1.0]])
    if angle:
        if out_size is None:
            raise ConfigError("resize_crop_matrix: out_size is needed for a rotation")
        cx, cy = (out_size[0] - 1) / 2, (out_size[1] - 1) / 2
        c, s = math.cos(angle), math.sin(angle)
        # Counter-clockwise on screen is clockwise in (u right, v down) coordinates.
        R = np.array([[c, s, cx - c * cx - s * cy], [-s, c, cy + s * cx - c * cy], [0.0, 0.0, 1.0]])
        A = R @ A
    return A


def flip_matrix(width: int) -> np.ndarray:
    """The pixel transform of a horizontal flip, ``u -> W - 1 - u``."""
    return np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def warp_images(images: torch.Tensor, transforms: Sequence[np.ndarray], out_size: tuple[int, int]) -> torch.Tensor:
    """Warp each camera's image by its pixel transform: ``[N, 3, H, W] -> [N, 3, H', W']``.

    Bilinear; pixels from outside the input are 0.
    """
    w, h = out_size
    out = []
    for img, A in zip(images, transforms):
        hwc = np.ascontiguousarray(img.detach().cpu().permute(1, 2, 0).numpy(), dtype=np.float32)
        scale = math.sqrt(abs(np.linalg.det(A[:2, :2])))
        if scale < 0.7:
            # Shrink with area averaging first (bilinear warping alone aliases), then warp the rest.
            h0, w0 = hwc.shape[:2]
            w1, h1 = max(1, round(w0 * scale)), max(1, round(h0 * scale))
            hwc = cv2.resize(hwc, (w1, h1), interpolation=cv2.INTER_AREA).reshape(h1, w1, -1)
            A = A @ np.linalg.inv(resize_crop_matrix((w1 / w0, h1 / h0)))
        warped = cv2.warpAffine(hwc, A[:2].astype(np.float64), (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out.append(torch.from_numpy(warped.reshape(h, w, -1)).permute(2, 0, 1))
    return torch.stack(out).contiguous()


def mirror_boxes(boxes: Boxes3D) -> Boxes3D:
    """Boxes mirrored in the ego x-z plane (``y -> -y``); rotations stay proper (``M R M``)."""
    M = torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=boxes.center.dtype))
    return Boxes3D(boxes.center @ M, boxes.size, M @ boxes.rotation @ M, boxes.category, boxes.instance, boxes.visibility)


@dataclass(frozen=True)
class ImageAugmentation:
    """LSS-style random resize, crop, rotation and flip.

    Args:
        resize: range of the extra scale factor applied on top of the resize to the output size
            (LSS draws from about +-8% around its base scale).
        rotate_deg: maximal in-plane rotation, degrees (LSS: 5.4).
        flip: probability of flipping a sample (all its cameras together, mirroring the world).
        crop: ``"random"`` places the crop window uniformly; ``"bottom"`` keeps the bottom of the
            image (the ground; LSS crops the sky off).
    """

    resize: tuple[float, float] = (0.92, 1.08)
    rotate_deg: float = 5.4
    flip: float = 0.5
    crop: str = "random"

    def __post_init__(self) -> None:
        lo, hi = self.resize
        if not (0 < lo <= hi):
            raise ConfigError(f"resize must be (lo, hi) with 0 < lo <= hi, got {list(self.resize)}", key="augment.resize")
        if not 0 <= self.flip <= 1:
            raise ConfigError(f"flip is a probability in [0, 1], got {self.flip}", key="augment.flip")
        if self.crop not in ("random", "bottom"):
            raise ConfigError(f"crop must be 'random' or 'bottom', got {self.crop!r}", key="augment.crop")

    def sample(self, rng: np.random.Generator, in_size: tuple[int, int], out_size: tuple[int, int]) -> np.ndarray:
        """A random pixel transform ``A`` (3x3) for one camera, flip excluded."""
        (w0, h0), (w, h) = in_size, out_size
        f = rng.uniform(*self.resize)
        sx, sy = f * w / w0, f * h / h0
        slack_x, slack_y = w * f - w, h * f - h
        ox = rng.uniform(min(0.0, slack_x), max(0.0, slack_x))
        oy = slack_y if self.crop == "bottom" else rng.uniform(min(0.0, slack_y), max(0.0, slack_y))
        angle = math.radians(rng.uniform(-self.rotate_deg, self.rotate_deg))
        return resize_crop_matrix((sx, sy), (ox, oy), angle, out_size)

    def sample_flip(self, rng: np.random.Generator) -> bool:
        return bool(rng.uniform() < self.flip)


@dataclass(frozen=True)
class ExtrinsicAugmentation:
    """Random rotation of the rig and the boxes together (the paper's extrinsic augmentation).

    Args:
        yaw_deg, pitch_deg, roll_deg: ``(lo, hi)`` bounds in degrees, e.g. those of the target rigs.

    Convention:
        The rotation ``G`` turns the whole rig about the mean of its camera centres, with the
        signs of vrkit's rig perturbations for a forward-looking camera: yaw + turns left (about
        ego z), pitch + looks up (about -y), roll + lowers the right side (about x). Extrinsics
        become ``G E`` and boxes ``G b``; the images are unchanged, so each camera still sees the
        boxes where its image shows them.
    """

    yaw_deg: tuple[float, float] = (0.0, 0.0)
    pitch_deg: tuple[float, float] = (0.0, 0.0)
    roll_deg: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("yaw_deg", "pitch_deg", "roll_deg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"expected (lo, hi) with lo <= hi, got {[lo, hi]}", key=f"extrinsic_augmentation.{name}")

    def sample(self, rng: np.random.Generator, extrinsics: np.ndarray) -> np.ndarray:
        """A random 4x4 ``G`` for a rig with ``extrinsics [N, 4, 4]``."""
        yaw, pitch, roll = (math.radians(rng.uniform(*getattr(self, n))) for n in ("yaw_deg", "pitch_deg", "roll_deg"))
        return self.rotation(yaw, pitch, roll, extrinsics[:, :3, 3].mean(0))

    @staticmethod
    def rotation(yaw: float, pitch: float, roll: float, pivot: np.ndarray) -> np.ndarray:
        """``G``: rotation by (yaw, pitch, roll) (rad) about ``pivot`` (ego, ``[3]``)."""
        R = rotation_z(yaw) @ rotation_y(-pitch) @ rotation_x(roll)
        return make_transform(R, pivot - R @ pivot)
