"""Small, real plugins for tests and docs: a BEV model, a view synthesizer and a data set.

They pass every conformance check, cost milliseconds, and are public so third-party plugin
authors can test their own code against them (pair your synthesizer with ``BoringDataset``,
train ``BoringBEVModel`` as a baseline, ...). Like Lightning's ``BoringModel``: boring on purpose,
but never fake: the model really lifts image features with the calibration, the synthesizer
really warps images.
"""

from __future__ import annotations

import functools
import math
import zlib
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from vrkit.data.bev import BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.data.sequence import LazyFrames
from vrkit.errors import RigError
from vrkit.interfaces import BEVModel, DatasetAdapter, ViewSynthesizer

__all__ = ["BoringBEVModel", "BoringSynthesizer", "BoringDataset", "boring_rig", "boring_frame"]


class BoringBEVModel(BEVModel):
    """A tiny lift-splat network: image features lifted at a few fixed depths and pooled on the grid.

    A two-layer conv encoder (stride 4) predicts ``channels`` features and a softmax over
    ``depths`` for every feature cell; each cell's centre pixel is unprojected at every depth
    with the intrinsics, moved to the ego frame with the extrinsics, and its depth-weighted
    features are averaged into the BEV cell below it; a two-layer conv head gives the logits.

    Shapes:
        images ``[B, N, 3, H, W]``, intrinsics ``[B, N, 3, 3]``, extrinsics ``[B, N, 4, 4]``
        (``sensor_to_ego``) -> logits ``[B, C, X, Y]`` with ``(C, X, Y) == grid.shape``.

    Convention:
        Pixel centres at integer coordinates (OpenCV): the centre of the stride-4 cell covering
        pixels ``4j .. 4j+3`` is ``u = 4j + 1.5``. Depth is z along the optical axis.

    Example:
        >>> model = BoringBEVModel(grid=BEVGrid(x=(0.0, 16.0), y=(-8.0, 8.0), resolution=1.0))
        >>> from vrkit.testing.bev import bev_inputs
        >>> model(*bev_inputs(2, 1, 32, 64)).shape
        torch.Size([2, 1, 16, 16])
    """

    image_stride = 4

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {"channels": 8}

    def __init__(self, grid: BEVGrid, channels: int = 16, depths: Sequence[float] = (2.0, 4.0, 6.0, 9.0, 13.0)) -> None:
        super().__init__(grid)
        self.channels = int(channels)
        # A buffer, so it follows .to(device) and .double() and is saved with the weights.
        self.register_buffer("depths", torch.as_tensor(list(depths), dtype=torch.float32), persistent=False)
        d = len(self.depths)
        self.encoder = nn.Sequential(
            nn.Conv2d(3, self.channels, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(self.channels, self.channels + d, 3, stride=2, padding=1),
        )
        self.head = nn.Sequential(
            nn.Conv2d(self.channels, self.channels, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(self.channels, grid.shape[0], 1),
        )

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
        B, N, _, H, W = images.shape
        C, D = self.channels, len(self.depths)
        _, X, Y = self.grid.shape
        out = self.encoder(images.flatten(0, 1))  # [B*N, C+D, h, w]
        h, w = out.shape[-2:]
        feats = out[:, :C].reshape(B, N, C, h * w).transpose(-1, -2)  # [B, N, h*w, C]
        depth_prob = out[:, C:].softmax(1).reshape(B, N, D, h * w).transpose(-1, -2)  # [B, N, h*w, D]
        lifted = feats[..., None, :] * depth_prob[..., None]  # [B, N, h*w, D, C]

        s = self.image_stride
        v, u = torch.meshgrid(
            torch.arange(h, device=images.device, dtype=images.dtype) * s + (s - 1) / 2,
            torch.arange(w, device=images.device, dtype=images.dtype) * s + (s - 1) / 2,
            indexing="ij",
        )
        pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(1, 1, h * w, 3)
        rays = pix @ torch.linalg.inv(intrinsics).transpose(-1, -2)  # [B, N, h*w, 3], z = 1
        points_cam = rays[..., None, :] * self.depths.to(images.dtype)[:, None]  # [B, N, h*w, D, 3]
        R, t = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
        points_ego = torch.einsum("bnij,bnpdj->bnpdi", R, points_cam) + t[:, :, None, None, :]

        i, j, inside = self.grid.cell_index(points_ego[..., :2])
        batch = torch.arange(B, device=images.device).view(B, 1, 1, 1).expand_as(i)
        flat = (batch * X * Y + i * Y + j)[inside]
        pooled = torch.zeros(B * X * Y, C, device=images.device, dtype=lifted.dtype)
        pooled.index_add_(0, flat, lifted[inside])
        count = torch.zeros(B * X * Y, device=images.device, dtype=lifted.dtype)
        count.index_add_(0, flat, torch.ones_like(flat, dtype=lifted.dtype))
        bev = (pooled / count.clamp(min=1)[:, None]).reshape(B, X, Y, C).permute(0, 3, 1, 2)
        return self.head(bev)


class BoringSynthesizer(ViewSynthesizer):
    """Rotation-only view synthesis: warp each image by the homography of the camera's rotation change.

    For source camera ``s`` and target camera ``t`` (pinhole intrinsics ``K``, ``sensor_to_ego``
    rotations ``R``) the pixel homography is ``H = K_t R_t^T R_s K_s^-1``. It is exact when the
    cameras share their optical centre (yaw, pitch, roll, intrinsics, resizing) and ignores
    translation (height, depth, lateral changes) otherwise. ``valid`` is where the warped image
    of ones (and of the source frame's own ``valid``, if any) is fully inside the source view.

    Depth, semantics and instance maps are dropped (they would need re-projection); boxes, pose
    and lidar points are in the ego frame and pass through.

    Convention:
        Pixel centres at integer coordinates (OpenCV), as ``kornia.geometry.transform.warp_perspective``
        with ``align_corners=True`` expects.
    """

    def synthesize_frame(self, frame: Frame, target) -> Frame:
        from kornia.geometry.transform import warp_perspective

        images = frame.images
        homographies = []
        for src, dst in zip(frame.rig.cameras, target.cameras):
            K_s, K_t = _pinhole(src), _pinhole(dst)
            R_s, R_t = np.asarray(src.sensor_to_ego)[:3, :3], np.asarray(dst.sensor_to_ego)[:3, :3]
            homographies.append(K_t @ R_t.T @ R_s @ np.linalg.inv(K_s))
        H_t = torch.as_tensor(np.stack(homographies), dtype=images.dtype, device=images.device)
        size = (target.cameras[0].height, target.cameras[0].width)
        warped = warp_perspective(images, H_t, size, align_corners=True).clamp(0, 1)
        coverage = torch.ones_like(images[:, :1]) if frame.valid is None else frame.valid.to(images.dtype)
        valid = warp_perspective(coverage, H_t, size, align_corners=True) >= 1.0 - 1e-4
        return frame.replace(
            images=warped, rig=target, valid=valid, depth=None, lidar_depth=None, semantics=None, instances=None
        )


def _pinhole(camera) -> np.ndarray:
    try:
        return np.asarray(camera.intrinsics, dtype=np.float64)
    except RigError as err:
        raise RigError(f"BoringSynthesizer needs pinhole cameras; camera {camera.name}: {err}") from err


def boring_rig(preset: str = "nuscenes_front", width: int = 64, height: int = 32, cameras: int | None = None):
    """A small rig: a vrkit preset resized to ``width`` x ``height``, optionally only its first ``cameras``.

    The default is nuScenes CAM_FRONT at 64 x 32; ``boring_rig("nuscenes_6cam", cameras=2)`` gives
    a two-camera rig named ``nuscenes_6cam[:2]``.
    """
    from vrkit.rig import RigSpec
    from vrkit.rig import preset as load_preset

    rig = load_preset(preset).resized(width, height)
    if cameras is not None and cameras != len(rig.cameras):
        rig = RigSpec(f"{rig.name}[:{int(cameras)}]", rig.cameras[: int(cameras)], rig.deltas)
    return rig


class BoringDataset(DatasetAdapter):
    """A few deterministic frames of smooth noise with cars around the ego vehicle, on a small rig.

    Recorded-style (``renders_any_rig = False``): it serves only its own rig. Frame ``i`` of a
    split is a pure function of ``(seed, split, i)``; cars keep their ``instance`` ids and drive
    forward 0.5 m per frame while the ego vehicle moves 1 m per frame, so the frames form a
    sequence whose ``neighbours`` are ``{-1: i - 1, +1: i + 1}`` where those exist.

    Args:
        num_frames: frames per split.
        seed: changes every image and box.
        preset, width, height, cameras: the rig (see :func:`boring_rig`).
        cars: boxes per frame.
    """

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {"num_frames": 3}

    def __init__(self, num_frames: int = 4, seed: int = 0, preset: str = "nuscenes_front",
                 width: int = 64, height: int = 32, cameras: int | None = None, cars: int = 3) -> None:
        self.num_frames, self.seed, self.cars = int(num_frames), int(seed), int(cars)
        self._rig = boring_rig(preset, width, height, cameras)

    def splits(self) -> tuple[str, ...]:
        return ("train", "val")

    def source_rig(self):
        return self._rig

    def frames(self, split: str, rig=None) -> Sequence[Frame]:
        self.check_split(split)
        return LazyFrames(self.num_frames, functools.partial(self.frame, split, rig=self.check_rig(rig)))

    def frame(self, split: str, index: int, rig) -> Frame:
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + zlib.crc32(split.encode()) + index)
        base = torch.Generator().manual_seed(self.seed * 1_000_003 + zlib.crc32(split.encode()))
        n_cam = len(rig.cameras)
        width, height = rig.cameras[0].width, rig.cameras[0].height
        coarse = torch.rand(n_cam, 3, max(height // 8, 2), max(width // 8, 2), generator=gen)
        images = nn.functional.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=False)
        start = torch.rand(self.cars, 3, generator=base, dtype=torch.float64)
        center = torch.stack([4.0 + 20.0 * start[:, 0] + 0.5 * index, -8.0 + 16.0 * start[:, 1], torch.full_like(start[:, 2], 0.8)], -1)
        yaw = (start[:, 2] - 0.5) * math.pi / 4
        boxes = Boxes3D.from_yaw(
            center, [[4.5, 1.9, 1.6]] * self.cars, yaw, ["vehicle.car"] * self.cars, instance=list(range(self.cars))
        )
        pose = np.eye(4)
        pose[0, 3] = float(index)
        neighbours = {k: index + k for k in (-1, 1) if 0 <= index + k < self.num_frames}
        return Frame(
            images=images.clamp(0, 1), rig=rig, boxes=boxes, ego_pose=pose, scene=f"boring-{split}",
            timestamp=0.5 * index, token=f"boring-{split}-{index:03d}", neighbours=neighbours,
        )


def boring_frame(index: int = 0, *, split: str = "train", seed: int = 0, rig=None) -> Frame:
    """Frame ``index`` of the default :class:`BoringDataset`, or the same content generated for ``rig``.

    ``rig`` may be any rig whose cameras share one image size (handy for multi-camera tests).
    """
    data = BoringDataset(num_frames=max(index + 1, 2), seed=seed)
    return data.frame(split, index, rig if rig is not None else data.source_rig())
