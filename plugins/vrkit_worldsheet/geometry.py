"""Frame-level geometry shared by the lattice-mesh synthesizers and their training."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from vrkit.render.mesh import MeshRender, lattice_mesh, lattice_pixels, render_mesh

__all__ = ["camera_models", "relative_pose", "ground_depth", "sample_lattice", "render_lattice"]


def camera_models(rig) -> list:
    """The projection models of ``rig``'s cameras, in order."""
    return [cam.model for cam in rig.cameras]


def relative_pose(world_T_src: np.ndarray, src_cam, world_T_tgt: np.ndarray, tgt_cam) -> np.ndarray:
    """``source_to_target`` (4x4): source-camera coordinates to target-camera coordinates.

    Convention:
        ``world_T_*`` are ego poses (``world_T_ego``); the cameras' ``sensor_to_ego`` place them on
        the vehicle. For a rig change at one instant pass the same ego pose twice.
    """
    w_src = np.asarray(world_T_src, dtype=np.float64) @ src_cam.sensor_to_ego
    w_tgt = np.asarray(world_T_tgt, dtype=np.float64) @ tgt_cam.sensor_to_ego
    return np.linalg.solve(w_tgt, w_src)


def ground_depth(camera, rows: int, cols: int, far: float, dtype=torch.float32, device=None) -> torch.Tensor:
    """Camera-z depth ``[rows, cols]`` of the ground plane (ego z = 0) at the lattice vertices.

    Vertices whose ray misses the ground in front of the camera, or meets it beyond ``far``,
    get ``far``: the prior a driving scene suggests before anything is known about it.
    """
    pix = lattice_pixels(rows, cols, camera.width, camera.height, dtype=torch.float64, device=device)
    rays = camera.model.unproject(pix)  # camera frame, unit
    R = torch.tensor(camera.sensor_to_ego[:3, :3], dtype=torch.float64, device=device)
    h = float(camera.sensor_to_ego[2, 3])
    down = -(rays @ R.T)[..., 2]  # how fast each ray descends in the ego frame
    dist = torch.where(down > 1e-9, h / down.clamp_min(1e-9), torch.full_like(down, float("inf")))
    z = dist * rays[..., 2]
    z = torch.where((z > 0) & (h > 0), z, torch.full_like(z, far)).clamp(max=far)
    return z.to(dtype)


def sample_lattice(maps: torch.Tensor, rows: int, cols: int, mode: str = "nearest") -> torch.Tensor:
    """Values of per-pixel ``maps [B, C, H, W]`` at the lattice vertices: ``[B, C, rows, cols]``."""
    H, W = maps.shape[-2:]
    pix = lattice_pixels(rows, cols, W, H, dtype=maps.dtype, device=maps.device)
    grid = torch.stack([(pix[..., 0] + 0.5) / W * 2 - 1, (pix[..., 1] + 0.5) / H * 2 - 1], -1)
    return F.grid_sample(maps, grid[None].expand(maps.shape[0], -1, -1, -1), mode=mode, padding_mode="border", align_corners=False)


def render_lattice(
    images: torch.Tensor,
    depth: torch.Tensor,
    offsets: torch.Tensor | None,
    source_models: Sequence,
    target_models: Sequence,
    source_to_target: torch.Tensor,
    size: tuple[int, int],
    *,
    texture_mask: torch.Tensor | None = None,
    max_depth_ratio: float | None = None,
) -> MeshRender:
    """Build lattice meshes from ``depth [B, rows, cols]`` (+ ``offsets``) over ``images [B, 3, H, W]``
    and render them into the target cameras (see :func:`vrkit.render.mesh.render_mesh`)."""
    H, W = images.shape[-2:]
    vertices, faces = lattice_mesh(list(source_models), depth, offsets, W, H)
    return render_mesh(
        vertices, faces, images, list(source_models), list(target_models), source_to_target.to(vertices.dtype), size,
        texture_mask=texture_mask, max_depth_ratio=max_depth_ratio,
    )
