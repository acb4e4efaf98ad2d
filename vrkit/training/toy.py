"""A tiny renderable world of box-shaped cars on a textured ground, for tests and benchmarks.

It exists so the BEV models can be trained and checked before (and independently of) the
procedural world plugin: cars are 3D boxes whose faces are projected through each camera and
filled (painter's order, shaded by face orientation and faded with distance) over a ground
plane textured in world coordinates (asphalt road with lane marks, grass, noise), so image
rows, object sizes and texture all carry depth cues a model can learn from.

Like the paper's CARLA data, boxes no camera sees at least ``min_visible_pixels`` of are left out
of the labels; ``visibility`` holds each kept box's visible fraction (visible pixels over the
pixels it would cover unoccluded).
"""

from __future__ import annotations

import functools
import math
import zlib
from typing import Any, Sequence

import cv2
import numpy as np
import torch

from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.data.sequence import LazyFrames
from vrkit.errors import ConfigError
from vrkit.interfaces import DatasetAdapter
from vrkit.rig import RigSpec, preset

__all__ = ["ToyBoxWorld", "render_toy_frame", "toy_rig"]

_FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))
_NEAR = 0.2


def toy_rig(name: str = "nuscenes_front", width: int = 176, height: int = 96) -> RigSpec:
    """A preset rig resized for quick CPU work (176x96 keeps nuScenes' field of view)."""
    return preset(name).resized(width, height)


def _ground_texture(x: np.ndarray, y: np.ndarray, road_half_width: float) -> np.ndarray:
    """RGB of ground points (ego metres) ``[..., 3]``: road with dashed lane marks, grass, noise."""
    noise = 0.5 + 0.25 * (np.sin(1.7 * x + 0.3 * y) * np.sin(2.3 * y - 0.7 * x)) + 0.25 * np.sin(0.37 * x) * np.cos(0.41 * y)
    road = np.abs(y) < road_half_width
    rgb = np.where(road[..., None], np.array([0.33, 0.33, 0.35]), np.array([0.25, 0.45, 0.2]))
    rgb = rgb * (0.8 + 0.4 * noise[..., None])
    marks = road & (np.abs(np.abs(y) - road_half_width / 2) < 0.12) & (np.mod(x, 6.0) < 3.0)
    edges = np.abs(np.abs(y) - road_half_width) < 0.15
    rgb = np.where((marks | edges)[..., None], np.array([0.9, 0.9, 0.85]), rgb)
    # A coarse checker of tiles every 4 m gives far-field texture whose size shrinks with distance.
    tile = ((np.floor(x / 4.0) + np.floor(y / 4.0)) % 2)[..., None] * 0.06
    return np.clip(rgb + tile, 0, 1)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Clip a camera-frame polygon ``[K, 3]`` to ``z >= _NEAR`` (Sutherland-Hodgman, one plane)."""
    out = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        ina, inb = a[2] >= _NEAR, b[2] >= _NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (_NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out)


def render_toy_frame(rig: RigSpec, boxes: Boxes3D, colours: np.ndarray, *, road_half_width: float = 7.0, min_visible_pixels: int = 3, fog: float = 80.0, token: str = "") -> Frame:
    """Render ``boxes`` (ego frame) with ``colours [M, 3]`` through every camera of ``rig``.

    Returns a :class:`Frame` whose boxes are those some camera sees at least
    ``min_visible_pixels`` of, with their visible fraction in ``visibility``.
    """
    n = len(boxes)
    corners = boxes.corners().numpy()  # [M, 8, 3]
    visible = np.zeros(n)
    full = np.zeros(n)
    images = []
    light = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    for cam in rig.cameras:
        K, E = cam.intrinsics, np.asarray(cam.sensor_to_ego)
        R, t = E[:3, :3], E[:3, 3]
        w, h = cam.width, cam.height
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T @ R.T  # ego directions
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -t[2] / rays[..., 2]
        ground = (rays[..., 2] < -1e-6) & (s > 0)
        gx, gy = t[0] + s * rays[..., 0], t[1] + s * rays[..., 1]
        dist = np.where(ground, s * np.linalg.norm(rays, axis=-1), np.inf)
        sky = np.array([0.55, 0.7, 0.9]) * (0.85 + 0.15 * (vv / h))[..., None]
        img = np.where(ground[..., None], _ground_texture(np.where(ground, gx, 0), np.where(ground, gy, 0), road_half_width), sky)
        haze = np.exp(-np.where(ground, dist, 1e9) / fog)[..., None]
        img = img * haze + np.array([0.7, 0.75, 0.8]) * (1 - haze)
        ids = np.full((h, w), -1, dtype=np.int32)
        cam_pts = (corners - t) @ R  # [M, 8, 3] camera frame
        order = np.argsort(-np.linalg.norm(boxes.center.numpy() - t, axis=-1))
        for k in order:
            faces = []
            for f in _FACES:
                poly = _clip_near(cam_pts[k, list(f)])
                if len(poly) < 3:
                    continue
                centre = corners[k, list(f)].mean(0)
                normal = centre - boxes.center[k].numpy()
                normal /= np.linalg.norm(normal) + 1e-12
                if np.dot(normal, centre - t) >= 0:  # back face
                    continue
                uv = poly @ K.T
                uv = uv[:, :2] / uv[:, 2:3]
                if np.abs(uv).max() > 1e5:
                    continue
                shade = 0.45 + 0.55 * max(float(np.dot(normal, light)), 0.0)
                depth = float(np.linalg.norm(centre - t))
                faces.append((np.round(uv * 4).astype(np.int32), shade, depth))
            if not faces:
                continue
            own = np.zeros((h, w), dtype=np.uint8)
            for uv, shade, depth in faces:
                cv2.fillPoly(own, [uv], 1, lineType=cv2.LINE_8, shift=2)
                mask = np.zeros((h, w), dtype=np.uint8)
                cv2.fillPoly(mask, [uv], 1, lineType=cv2.LINE_8, shift=2)
                m = mask.astype(bool)
                a = math.exp(-depth / fog)
                img[m] = (colours[k] * shade) * a + np.array([0.7, 0.75, 0.8]) * (1 - a)
                ids[m] = k
            full[k] += own.sum()
        counts = np.bincount(ids[ids >= 0].ravel(), minlength=n)
        visible += counts[:n]
        images.append(torch.from_numpy(img.astype(np.float32)).permute(2, 0, 1))
    keep = visible >= min_visible_pixels
    vis = np.where(full > 0, visible / np.maximum(full, 1), 0.0)
    kept = boxes.select(torch.from_numpy(keep))
    kept = Boxes3D(kept.center, kept.size, kept.rotation, kept.category, kept.instance, torch.from_numpy(vis[keep]).double())
    return Frame(images=torch.stack(images).clamp(0, 1), rig=rig, boxes=kept, token=token)


class ToyBoxWorld(DatasetAdapter):
    """Random scenes of box cars on a road, rendered through any pinhole rig.

    Args:
        num_frames: frames per split; frame ``i`` is a pure function of ``(seed, split, i)``, and
            the ``"train"`` and ``"test"`` splits never share a scene.
        cars: ``(min, max)`` cars per scene.
        area: ``((x_min, x_max), (y_min, y_max))`` metres where cars are placed.
        rig: the source rig (default: ``nuscenes_front`` at 176x96).
        min_visible_pixels: boxes seen by fewer pixels are dropped from the labels.
    """

    renders_any_rig = True

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {"num_frames": 2, "rig": toy_rig(width=64, height=32)}

    def __init__(self, num_frames: int = 64, seed: int = 0, cars: tuple[int, int] = (4, 10), area: tuple[tuple[float, float], tuple[float, float]] = ((3.0, 50.0), (-25.0, 25.0)), rig: RigSpec | None = None, min_visible_pixels: int = 3):
        if isinstance(num_frames, bool) or not isinstance(num_frames, int) or num_frames < 0:
            raise ConfigError(f"expected a whole number of frames >= 0, got {num_frames!r}", key="num_frames")
        self.num_frames, self.seed, self.cars, self.area = int(num_frames), int(seed), tuple(cars), area
        self._rig = rig or toy_rig()
        self.min_visible_pixels = min_visible_pixels

    def splits(self) -> tuple[str, ...]:
        return ("train", "val", "test")

    def source_rig(self) -> RigSpec:
        return self._rig

    def frames(self, split: str, rig: RigSpec | None = None) -> Sequence[Frame]:
        self.check_split(split)
        return LazyFrames(self.num_frames, functools.partial(self.frame, split, rig=self.check_rig(rig)))

    def scene(self, split: str, index: int) -> tuple[Boxes3D, np.ndarray]:
        """The boxes (ego frame) and colours of scene ``index`` of ``split``."""
        rng = np.random.default_rng([self.seed, zlib.crc32(split.encode()), index])
        (x0, x1), (y0, y1) = self.area
        m = int(rng.integers(self.cars[0], self.cars[1] + 1))
        centres, yaws, sizes = [], [], []
        for _ in range(50 * m):
            if len(centres) == m:
                break
            on_road = rng.uniform() < 0.6
            x = rng.uniform(x0, x1)
            y = rng.choice([-5.25, -1.75, 1.75, 5.25]) + rng.normal(0, 0.3) if on_road else rng.uniform(y0, y1)
            size = np.array([rng.uniform(3.8, 5.2), rng.uniform(1.7, 2.1), rng.uniform(1.4, 1.9)])
            if rng.uniform() < 0.1:  # a van or truck
                size *= np.array([1.5, 1.15, 1.5])
            yaw = (0.0 if y > 0 else math.pi) + rng.normal(0, 0.08) if on_road else rng.uniform(-math.pi, math.pi)
            if any(np.hypot(x - c[0], y - c[1]) < 0.6 * (size[0] + s[0]) for c, s in zip(centres, sizes)):
                continue
            centres.append((x, y, size[2] / 2))
            yaws.append(yaw)
            sizes.append(size)
        boxes = Boxes3D.from_yaw(np.array(centres).reshape(-1, 3), np.array(sizes).reshape(-1, 3), yaws, ["vehicle.car"] * len(centres))
        colours = rng.uniform(0.05, 0.95, size=(len(centres), 3))
        return boxes, colours

    def frame(self, split: str, index: int, rig: RigSpec) -> Frame:
        boxes, colours = self.scene(split, index)
        return render_toy_frame(rig, boxes, colours, min_visible_pixels=self.min_visible_pixels, token=f"toy-{split}-{index}")
