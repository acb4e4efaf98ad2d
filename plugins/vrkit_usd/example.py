"""A tiny stage in the style of a foreign export (centimetres, Y up, both label forms), for
``USDSceneAdapter.example_options()``, tests and documentation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vrkit.cache import cache_root
from vrkit.render.usd_author import StageAuthor

__all__ = ["example_stage", "write_example_stage"]

_Y_UP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)  # Z-up world -> Y-up stage


def _box(lo, hi):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    return np.asarray(v, float), quads


def write_example_stage(path: str | Path, *, units: float = 0.01, up: str = "Y", frames: int = 3, camera=None) -> Path:
    """A street with a parked car, a car driving ahead of the ego and a camera on the ego.

    The scene is described in metres with Z up and written in ``units`` metres per unit with
    ``up`` as up axis, so stages differing only in units and axes show the same scene.
    """
    from vrkit.rig import preset

    s = 1.0 / units
    conv = np.diag([s, s, s, 1.0])
    if up.upper() == "Y":
        conv = _Y_UP @ conv
    a = StageAuthor(meters_per_unit=units, up_axis=up, fps=10.0, frames=frames)

    def pts(v):
        return (np.c_[v, np.ones(len(v))] @ conv.T)[:, :3]

    def mat(m):
        return conv @ m @ np.linalg.inv(conv)

    ground, gq = _box((-50, -30, -0.1), (150, 30, 0.0))
    a.xform("/World/Street")
    a.label("/World/Street", "road", form="legacy")
    a.mesh("/World/Street/ground", pts(ground), gq, color=(0.25, 0.25, 0.27))
    # A parked car (legacy Omniverse labels): body and cabin as separate meshes.
    a.xform("/World/Parked", mat(np.array([[1, 0, 0, 14.0], [0, 1, 0, 3.0], [0, 0, 1, 0], [0, 0, 0, 1]])))
    a.label("/World/Parked", "car", form="legacy")
    body, bq = _box((-2.25, -0.9, 0.2), (2.25, 0.9, 0.9))
    cabin, cq = _box((-1.2, -0.8, 0.9), (1.0, 0.8, 1.45))
    a.mesh("/World/Parked/body", pts(body), bq, face_colors=np.tile([0.7, 0.1, 0.1], (6, 1)))
    a.mesh("/World/Parked/cabin", pts(cabin), cq, color=(0.1, 0.1, 0.12))
    # A moving truck (OpenUSD SemanticsLabelsAPI), 8 m/s ahead of the ego.
    times = np.arange(frames) / 10.0
    ms = [mat(np.array([[1, 0, 0, 20.0 + 8.0 * t], [0, 1, 0, 0.0], [0, 0, 1, 0], [0, 0, 0, 1]])) for t in times]
    a.xform("/World/Truck", np.stack(ms), times=times)
    a.label("/World/Truck", "truck", form="labels")
    tb, tq = _box((-3.5, -1.2, 0.3), (3.5, 1.2, 3.0))
    a.mesh("/World/Truck/box", pts(tb), tq, color=(0.9, 0.9, 0.9))
    # The ego drives at 5 m/s with the camera on it.
    em = [mat(np.array([[1, 0, 0, 5.0 * t], [0, 1, 0, 0.0], [0, 0, 1, 0], [0, 0, 0, 1]])) for t in times]
    a.xform("/World/Ego", np.stack(em), times=times)
    cam = camera or preset("nuscenes_front").resized(64, 36).cameras[0]
    a.camera(f"/World/Ego/{cam.name}", cam, pose=_camera_pose(cam, conv))
    return a.save(path)


def _camera_pose(cam, conv):
    """The camera's ego-relative pose expressed in the stage's axes (translation in metres)."""
    rot = conv[:3, :3] / np.linalg.norm(conv[:3, 0])
    m = np.eye(4)
    m[:3, :3] = rot @ np.asarray(cam.sensor_to_ego)[:3, :3]
    m[:3, 3] = rot @ np.asarray(cam.sensor_to_ego)[:3, 3]
    return m


def example_stage() -> Path:
    """The example stage in the cache folder (written on first use)."""
    path = cache_root() / "usd" / "example-v1" / "street_cm_yup.usda"
    if not path.is_file():
        write_example_stage(path)
    return path
