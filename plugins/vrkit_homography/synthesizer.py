"""Warp images between rigs with plane-induced homographies.

A pure rotation about the optical centre maps pixels exactly by the infinite homography
``K_t R_t^T R_s K_s^-1``. A translation has no single homography; the one induced by the ground
plane (ego z = 0) is exact on the road surface, and for pixels whose target ray never meets the
ground in front of the camera (sky, the upper part of buildings) vrkit falls back to the
infinite homography, which is exact for distant content. Neither is right for near objects
standing on the road: that is what makes it a baseline.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from vrkit.data import Frame
from vrkit.interfaces import ViewSynthesizer
from vrkit.rig import RigSpec

__all__ = ["HomographySynthesizer", "rotation_homography", "ground_plane_homography"]


def rotation_homography(K_s: torch.Tensor, ego_T_s: torch.Tensor, K_t: torch.Tensor, ego_T_t: torch.Tensor) -> torch.Tensor:
    """Pixel homography ``[..., 3, 3]`` from source to target for content at infinity.

    Convention:
        ``K_*`` are ``[..., 3, 3]`` pinhole intrinsics, ``ego_T_*`` are ``[..., 4, 4]`` sensor_to_ego.
        The result maps homogeneous source pixels to target pixels: ``p_t ~ H p_s``.
    """
    R = ego_T_t[..., :3, :3].transpose(-1, -2) @ ego_T_s[..., :3, :3]
    return K_t @ R @ torch.linalg.inv(K_s)


def ground_plane_homography(
    K_s: torch.Tensor, ego_T_s: torch.Tensor, K_t: torch.Tensor, ego_T_t: torch.Tensor
) -> torch.Tensor:
    """Pixel homography ``[..., 3, 3]`` from source to target induced by the ground plane z = 0.

    For a ground point seen at ``x_s`` in source camera coordinates, ``n_s . x_s = -h_s`` with
    ``n_s = R_s^T e_z`` and ``h_s`` the source camera's height, so
    ``x_t = R_t^T (R_s x_s + c_s - c_t) = (R_t^T R_s - R_t^T (c_s - c_t) n_s^T / h_s) x_s``:
    an exact linear map, not only up to scale, so the sign of depth is preserved.

    Convention:
        As :func:`rotation_homography`; the source camera must be above the ground (h_s > 0).
    """
    R_s, c_s = ego_T_s[..., :3, :3], ego_T_s[..., :3, 3]
    R_t, c_t = ego_T_t[..., :3, :3], ego_T_t[..., :3, 3]
    n_s = R_s[..., 2, :]  # e_z expressed in source camera axes: row 2 of R_s == (R_s^T e_z)^T
    h_s = c_s[..., 2:3]
    M = R_t.transpose(-1, -2) @ R_s - (R_t.transpose(-1, -2) @ (c_s - c_t)[..., :, None]) @ (n_s / h_s)[..., None, :]
    return K_t @ M @ torch.linalg.inv(K_s)


class HomographySynthesizer(ViewSynthesizer):
    """Re-render frames into a target rig by homography warping (no fitting, any device).

    Args:
        mode: ``"auto"`` uses the ground-plane homography where the target ray meets the ground in
            front of both cameras and the infinite homography elsewhere; ``"rotation"`` ignores
            translation; ``"ground"`` uses the ground plane everywhere it is defined and marks the
            rest invalid.
        interpolation: ``"bilinear"`` or ``"nearest"``.
        max_ground_distance: ground points farther than this (metres) from the target camera use the
            infinite homography instead; far-away ground is where the two agree anyway and where the
            ground homography's stretching is worst.
    """

    def __init__(self, mode: str = "auto", interpolation: str = "bilinear", max_ground_distance: float = 200.0):
        from vrkit.errors import ConfigError

        if mode not in ("auto", "rotation", "ground"):
            raise ConfigError(f"expected one of auto, rotation, ground, got {mode!r}", key="synthesizers.homography.options.mode")
        if interpolation not in ("bilinear", "nearest"):
            raise ConfigError(
                f"expected bilinear or nearest, got {interpolation!r}", key="synthesizers.homography.options.interpolation"
            )
        if not max_ground_distance > 0:
            raise ConfigError("expected a positive distance in metres", key="synthesizers.homography.options.max_ground_distance")
        self.mode, self.interpolation, self.max_ground_distance = mode, interpolation, float(max_ground_distance)
        # Sampling grids by calibration pair: they depend on nothing else, and a sweep has few rigs.
        self._grid_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def synthesize_frame(self, frame: Frame, target: RigSpec) -> Frame:
        images = frame.images
        dtype, device = images.dtype, images.device
        as_t = lambda x: torch.as_tensor(x, dtype=torch.float64, device=device)
        K_s = as_t(frame.rig.intrinsics_tensor(torch.float64))
        T_s = as_t(frame.rig.extrinsics_tensor(torch.float64))
        K_t = as_t(target.intrinsics_tensor(torch.float64))
        T_t = as_t(target.extrinsics_tensor(torch.float64))
        width, height = target.cameras[0].width, target.cameras[0].height
        warped, valid = self.warp(images[None], K_s[None], T_s[None], K_t[None], T_t[None], (height, width))
        return frame.replace(
            # Bilinear weights summing to 1 + 1 ulp can lift a white pixel just above 1.
            images=warped[0].clamp(0, 1).to(dtype),
            rig=target,
            valid=valid[0],
            depth=None,
            lidar_depth=None,
            semantics=None,
            instances=None,
        )

    def warp(
        self,
        images: torch.Tensor,
        K_s: torch.Tensor,
        ego_T_s: torch.Tensor,
        K_t: torch.Tensor,
        ego_T_t: torch.Tensor,
        size: tuple[int, int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Batched warp: ``images [B, N, 3, H, W]`` to the target size ``(H_t, W_t)``.

        Returns ``(images [B, N, 3, H_t, W_t], valid [B, N, 1, H_t, W_t] bool)``. Calibrations are
        ``[B, N, 3, 3]`` and ``[B, N, 4, 4]``. The sampling grid depends only on the calibrations, so
        it is computed (in float64, for accuracy) once per distinct calibration in the batch and
        cached across calls: a data set of one rig pays for it once.
        """
        B, N, C, H, W = images.shape
        H_t, W_t = size
        calib = torch.cat(
            [x.detach().to(torch.float64).reshape(B * N, -1) for x in (K_s, ego_T_s, K_t, ego_T_t)], -1
        ).cpu()
        grids, valids = [], []
        for row in calib:
            grid, valid = self._grid(row, (H, W), (H_t, W_t), images.device)
            grids.append(grid)
            valids.append(valid)
        grid = torch.stack(grids).to(images.dtype)  # [BN, H_t, W_t, 2]
        valid = torch.stack(valids).reshape(B, N, 1, H_t, W_t)
        flat = images.reshape(B * N, C, H, W)
        out = F.grid_sample(flat, grid, mode=self.interpolation, padding_mode="zeros", align_corners=True)
        out = out.reshape(B, N, C, H_t, W_t) * valid.to(out.dtype)
        return out, valid

    def _grid(
        self, calib: torch.Tensor, src_size: tuple[int, int], size: tuple[int, int], device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised sampling grid ``[H_t, W_t, 2]`` and valid mask ``[H_t, W_t]`` for one camera pair."""
        key = (calib.numpy().tobytes(), src_size, size, str(device))
        cache = self._grid_cache
        if key in cache:
            return cache[key]
        H, W = src_size
        H_t, W_t = size
        f64 = dict(dtype=torch.float64, device=device)
        c = calib.to(**f64)
        K_s, ego_T_s = c[:9].reshape(3, 3), c[9:25].reshape(4, 4)
        K_t, ego_T_t = c[25:34].reshape(3, 3), c[34:50].reshape(4, 4)
        # Target pixel centres (OpenCV: pixel (col, row) has its centre at (col, row)).
        v, u = torch.meshgrid(torch.arange(H_t, **f64), torch.arange(W_t, **f64), indexing="ij")
        p_t = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)  # [P, 3]

        src_inf, ok_inf = self._map(torch.linalg.inv(rotation_homography(K_s, ego_T_s, K_t, ego_T_t)), p_t)
        if self.mode == "rotation":
            src, ok = src_inf, ok_inf
        else:
            src_gnd, ok_gnd = self._map(torch.linalg.inv(ground_plane_homography(K_s, ego_T_s, K_t, ego_T_t)), p_t)
            # Where does the target ray meet the ground? Only rays going down, not too far away.
            rays_e = p_t @ (ego_T_t[:3, :3] @ torch.linalg.inv(K_t)).T  # [P, 3] in ego axes
            h_t = ego_T_t[2, 3]
            dist = h_t / (-rays_e[:, 2]).clamp_min(1e-12) * rays_e.norm(dim=-1)
            hits = (rays_e[:, 2] < 0) & (h_t > 0) & (dist <= self.max_ground_distance) & ok_gnd
            if self.mode == "ground":
                src, ok = src_gnd, hits
            else:
                src = torch.where(hits[:, None], src_gnd, src_inf)
                ok = torch.where(hits, ok_gnd, ok_inf)
        inside = (src[:, 0] >= 0) & (src[:, 0] <= W - 1) & (src[:, 1] >= 0) & (src[:, 1] <= H - 1) & ok
        # Normalise to grid_sample's [-1, 1] with align_corners=True: pixel 0 -> -1, W-1 -> +1.
        grid = torch.stack([src[:, 0] / max(W - 1, 1) * 2 - 1, src[:, 1] / max(H - 1, 1) * 2 - 1], -1)
        result = (grid.reshape(H_t, W_t, 2), inside.reshape(H_t, W_t))
        if len(cache) >= 32:  # a sweep has a handful of rigs; bound memory for long-running jobs
            cache.pop(next(iter(cache)))
        cache[key] = result
        return result

    @staticmethod
    def _map(H_inv: torch.Tensor, p_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Source pixels for target pixels ``p_t [P, 3]`` and whether the source point lies in front."""
        q = p_t @ H_inv.T  # [P, 3]
        w = q[:, 2]
        in_front = w > 1e-9
        return q[:, :2] / torch.where(in_front, w, torch.ones_like(w))[:, None], in_front

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {}
