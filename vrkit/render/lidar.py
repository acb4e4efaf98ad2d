"""A spinning multi-beam lidar simulated with the ray caster, and its projection into cameras."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["Lidar", "sparse_depth"]


@dataclass(frozen=True)
class Lidar:
    """A roof-mounted spinning lidar, nuScenes-like by default (32 beams, +10 to -30 degrees).

    Args:
        beams: number of lasers, spread evenly in elevation.
        elevation_deg: (top, bottom) elevation of the beams in degrees.
        azimuth_steps: firings per revolution.
        max_range: returns beyond this many metres are dropped.
        position: mount point in the ego frame (metres); nuScenes' LIDAR_TOP sits at 1.84 m.
    """

    beams: int = 32
    elevation_deg: tuple[float, float] = (10.0, -30.0)
    azimuth_steps: int = 1024
    max_range: float = 70.0
    position: tuple[float, float, float] = (0.94, 0.0, 1.84)

    def directions(self) -> np.ndarray:
        """Unit beam directions in the ego frame, ``[beams * azimuth_steps, 3]``."""
        el = np.radians(np.linspace(self.elevation_deg[0], self.elevation_deg[1], self.beams))
        az = np.linspace(-math.pi, math.pi, self.azimuth_steps, endpoint=False)
        e, a = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)

    def scan(self, renderer, world_T_ego: np.ndarray, time: float) -> np.ndarray:
        """Points hit within range, in the ego frame, ``[P, 3]`` float32."""
        d_ego = self.directions()
        d = d_ego @ np.ascontiguousarray(world_T_ego[:3, :3].T)  # a transposed view would make matmul slow
        o = np.broadcast_to(world_T_ego[:3, :3] @ np.asarray(self.position) + world_T_ego[:3, 3], d.shape)
        grid = (self.beams, self.azimuth_steps)
        key = ("lidar_tiles", self)
        if key not in renderer._ray_cache:  # tiles of the beam grid, in the ego frame once
            renderer._ray_cache[key] = renderer._tiles(d_ego, grid)
        index, mean, half = renderer._ray_cache[key]
        tiles = (index, mean @ np.ascontiguousarray(world_T_ego[:3, :3].T), half)
        hits = renderer.cast(o, d, time, grid=grid, _tiles=tiles)
        keep = hits.hit & (hits.t <= self.max_range)
        pts = np.asarray(self.position)[None] + d_ego[keep] * hits.t[keep, None]
        return pts.astype(np.float32)


def sparse_depth(points_ego: np.ndarray, camera) -> np.ndarray:
    """Lidar points splatted into ``camera``: ``[H, W]`` float32 depth (z in the camera), 0 where
    no point lands; the nearest point wins where several share a pixel."""
    h, w = camera.height, camera.width
    out = np.zeros((h, w), np.float32)
    if len(points_ego) == 0:
        return out
    uv, depth, visible = camera.project_ego(torch.as_tensor(points_ego, dtype=torch.float64))
    uv, depth, visible = uv.numpy(), depth.numpy(), visible.numpy()
    col = np.rint(uv[:, 0]).astype(np.int64)
    row = np.rint(uv[:, 1]).astype(np.int64)
    ok = visible & (depth > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    col, row, depth = col[ok], row[ok], depth[ok]
    order = np.argsort(-depth)  # far first, so the nearest is written last
    out[row[order], col[order]] = depth[order]
    return out
