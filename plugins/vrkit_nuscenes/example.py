"""A small generated nuScenes-format data set, for the conformance kit and ``vrkit plugins --check``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vrkit.cache import cache_root
from vrkit.data.frame import Frame
from vrkit.errors import ConfigError

__all__ = ["example_frames", "example_root", "with_lidar"]

#: Bump when the example data set changes.
EXAMPLE_VERSION = "1"


def with_lidar(frame: Frame) -> Frame:
    """``frame`` with lidar points: every box's corners and centre, and a ring of ground points."""
    corners = frame.boxes.corners().reshape(-1, 3).numpy() if len(frame.boxes) else np.zeros((0, 3))
    centres = frame.boxes.center.numpy()
    angle = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    ring = np.stack([12 * np.cos(angle), 12 * np.sin(angle), np.zeros_like(angle)], -1)
    points = np.concatenate([corners, centres, ring]).astype(np.float32)
    return frame.replace(lidar_points=torch.from_numpy(points))


def example_frames(num_frames: int = 3) -> dict[str, list[Frame]]:
    """Two splits of :class:`~vrkit.testing.BoringDataset` frames with lidar points."""
    from vrkit.testing.boring import BoringDataset

    data = BoringDataset(num_frames=num_frames)
    return {split: [with_lidar(f) for f in data.frames(split)] for split in data.splits()}


def example_root() -> Path:
    """The example data set's root (``v1.0-vrkit``), exported into the vrkit cache on first use."""
    from vrkit_nuscenes.export import export_nuscenes

    root = cache_root() / "nuscenes" / f"example-{EXAMPLE_VERSION}"
    if not (root / "v1.0-vrkit" / "map.json").is_file():
        try:
            export_nuscenes(example_frames(), root, image_format="png")
        except ConfigError:
            if not root.is_dir():  # another process finished first otherwise
                raise
    return root
