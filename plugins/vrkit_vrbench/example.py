"""Tiny trees in the release's two layouts, written from known boxes and calibrations.

For ``VRBenchAdapter.example_options()``, the tests and the documentation. Everything written is
derived from the arguments, so a reader can be checked against known answers.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np
import torch

from vrkit.cache import cache_root
from vrkit.data.boxes import Boxes3D
from vrkit.rig import CameraSpec, FThetaModel
from vrkit_vrbench.carla import INCH, parse_viewpoint_name
from vrkit_vrbench.drivesim import CAMERA_FOLDER, RAW, RECTIFIED, SENSOR

__all__ = [
    "CARLA_VIEWPOINTS",
    "CARLA_CALIB",
    "DRIVESIM_RIG",
    "example_boxes",
    "example_root",
    "write_carla_tree",
    "write_drivesim_tree",
    "drivesim_fisheye",
]

CARLA_VIEWPOINTS = ("pitch0", "pitch-4", "yaw16", "height15", "pitch_height-8_12")
#: nusccalib.json's form: horizontal fov (deg), CARLA yaw (deg, + right), translation (CARLA axes: y right).
CARLA_CALIB = {"fov": 64.56, "yaw": 0.0, "trans": [1.70, -0.016, 1.51]}
#: The DriveWorks sensor of the DRIVE Sim fixture (FLU, degrees, metres).
DRIVESIM_RIG = {"t": [1.80, 0.0, 1.45], "roll-pitch-yaw": [0.0, 1.0, 0.0]}


def example_boxes(frame: int) -> Boxes3D:
    """The vehicles of frame ``frame`` in the ego frame: a car ahead and a truck to the right."""
    return Boxes3D.from_yaw(
        [[10.0 + frame, 2.0, 0.8], [20.0, -5.0, 1.5]],
        [[4.0, 2.0, 1.6], [8.0, 2.5, 3.0]],
        [0.3, -0.5],
        ["vehicle.car", "vehicle.car"],
    )


def _image(width: int, height: int, seed: int) -> np.ndarray:
    """A deterministic BGR uint8 picture, different for every seed."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    img = np.stack([(u * 7 + seed * 31) % 256, (v * 11 + seed * 17) % 256, (u + v + seed * 53) % 256], -1)
    return img.astype(np.uint8)


def _write_image(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")


def _carla_corners(boxes: Boxes3D) -> list:
    """The release's form: per box ``[3, 8]`` (rows x, y, z) in CARLA's frame, its corner order."""
    corners = boxes.corners().numpy()[:, [3, 2, 1, 0, 7, 6, 5, 4]] * np.array([1.0, -1.0, 1.0])
    return [c.T.round(6).tolist() for c in corners]


def write_carla_tree(
    root: str | Path,
    *,
    viewpoints: Sequence[str] = CARLA_VIEWPOINTS,
    towns: Sequence[str] = ("town03", "town05"),
    frames: int = 3,
    size: tuple[int, int] = (32, 24),
    info_height: str = "m",
    pitch_sign: int = 1,
    scene: str = "scene-0061",
    calib: Mapping = CARLA_CALIB,
    nested: bool = True,
    missing_labels: Sequence[int] = (),
    cam_adjust: bool = True,
) -> Path:
    """A CARLA tree: ``root/<viewpoint>/home/carla/<town>/ep0/{info.json, NNNN_00.png}`` and ``nusccalib.json``.

    ``cam_adjust`` follows each folder name: pitch ``pitch_sign * name``, yaw as named, height
    ``name * 0.0254`` when ``info_height == "m"`` or as named (inches) when ``"inch"``. Frame k
    holds :func:`example_boxes` (k); frames in ``missing_labels`` have no boxes entry.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    lidar = {"fov": 0.0, "yaw": 0.0, "trans": [0.94, 0.0, 1.84]}
    (root / "nusccalib.json").write_text(json.dumps({scene: {"CAM_FRONT": dict(calib), "LIDAR_TOP": lidar}}))
    for v, name in enumerate(viewpoints):
        named = parse_viewpoint_name(name)
        height = named.get("height", 0.0)
        adjust = {
            "fov": 0.0,
            "yaw": named.get("yaw", 0.0),
            "pitch": pitch_sign * named.get("pitch", 0.0),
            "height": height * INCH if info_height == "m" else height,
        }
        for t, town in enumerate(towns):
            folder = root / name / ("home/carla" if nested else "") / town / "ep0"
            folder.mkdir(parents=True, exist_ok=True)
            boxes = [None if k in missing_labels else _carla_corners(example_boxes(k)) for k in range(frames)]
            while boxes and boxes[-1] is None:
                boxes.pop()
            info = {"scene_calib": scene, "boxes": boxes}
            if cam_adjust:
                info["cam_adjust"] = {"CAM_FRONT": adjust}
            (folder / "info.json").write_text(json.dumps(info))
            for k in range(frames):
                _write_image(folder / f"{k:04d}_00.png", _image(*size, seed=100 * v + 10 * t + k))
    return root


def drivesim_fisheye(width: int, height: int) -> dict:
    """DriveWorks ``properties`` of an f-theta camera whose raw images are ``width x height``.

    Given at four times that size, as the release's rigs are; theta = 60 degrees at the left and
    right image edges (a linear polynomial).
    """
    w, h = 4 * width, 4 * height
    k = math.radians(60.0) / (w / 2)
    return {"Model": "ftheta", "cx": str(w / 2), "cy": str(h / 2), "width": str(w), "height": str(h),
            "bw-poly": f"0 {k:.12g} 0 0 0"}


def _labels(frame: int) -> list:
    """Label items of one frame: a kept car, an occluded car, a pedestrian (both dropped)."""

    def item(name, center, dims, yaw_deg, occlusion):
        data = {"shape2d": {"attributes": [
            {"name": "occlusion_ratio", "numerical": occlusion},
            {"name": "cuboid3d_rig", "cuboid3d": {
                "center": dict(zip("xyz", center)), "dimensions": dict(zip("xyz", dims)),
                "orientation": {"x": yaw_deg, "y": 0.0, "z": 0.0}}},
        ]}}
        return {"label_family": "SHAPE2D", "label_name": name, "data": json.dumps(data)}

    return [
        item("automobile", [12.0 + frame, 1.5, 0.8], [4.5, 1.9, 1.6], 10.0, 0.2),
        item("automobile", [25.0, -3.0, 0.8], [4.5, 1.9, 1.6], 0.0, 0.8),
        item("person", [8.0, -2.0, 0.9], [0.5, 0.5, 1.8], 0.0, 0.0),
    ]


def _radial_image(cam: CameraSpec) -> np.ndarray:
    """Grey level ``1 - cos(theta)`` of each pixel's ray angle from the optical axis (BGR uint16 PNG).

    Smooth across the axis, so bilinear resampling reproduces it to a few 1e-5.
    """
    rays = cam.model.unproject(cam.pixel_grid(torch.float64))
    theta = torch.atan2(rays[..., :2].norm(dim=-1), rays[..., 2]).numpy()
    grey = np.round(np.clip(1.0 - np.cos(theta), 0, 1) * 65535).astype(np.uint16)
    return np.repeat(grey[..., None], 3, -1)


def write_drivesim_tree(
    root: str | Path,
    *,
    session: str = "5f8f235e-9304-11ed-8a70-6479f09080c1",
    indices: Sequence[int] = (0, 2, 3, 7, 10),
    frames: int = 2,
    size: tuple[int, int] = (48, 27),
    images: str = "rectified",
    rig: Mapping = DRIVESIM_RIG,
    missing_labels: Sequence[int] = (),
) -> Path:
    """A DRIVE Sim tree for one session: frames, per-frame label JSON and the session rig.

    ``images``: ``rectified`` writes ``rgb_jpeg_rectified/NNNNN.jpeg`` pictures; ``raw`` writes
    ``rgb_half_jpeg-100-xavierisp/NNNNN.png`` f-theta images whose grey level is ``1 - cos`` of the ray angle
    (see :func:`_radial_image`). Frames in ``missing_labels`` have no label file.
    """
    root = Path(root)
    props = drivesim_fisheye(*size)
    sensor = {"name": SENSOR, "properties": props, "nominalSensor2Rig_FLU": dict(rig)}
    rigs = root / "sql_template" / "session_rigs"
    rigs.mkdir(parents=True, exist_ok=True)
    (rigs / f"{session}.json").write_text(json.dumps({"rig": {"sensors": [{"name": "lidar:top", "properties": {}}, sensor]}}))
    fisheye = None
    if images == "raw":
        w0, h0 = int(props["width"]), int(props["height"])
        model = FThetaModel(float(props["cx"]), float(props["cy"]), tuple(float(c) for c in props["bw-poly"].split()), math.radians(179.0))
        fisheye = CameraSpec("raw", w0, h0, model, np.eye(4)).resized(*size)
    for idx in indices:
        cam = f"{CAMERA_FOLDER}_{idx}"
        labels = root / "sql_template" / "features" / session / cam
        labels.mkdir(parents=True, exist_ok=True)
        for k in range(frames):
            if images == "raw":
                _write_image(root / "frames" / session / cam / RAW / f"{k:05d}.png", _radial_image(fisheye))
            else:
                _write_image(root / "frames" / session / cam / RECTIFIED / f"{k:05d}.jpeg", _image(*size, seed=idx * 10 + k))
            if k not in missing_labels:
                (labels / f"{k:05d}.json").write_text(json.dumps(_labels(k)))
    return root


def example_root(kind: str) -> Path:
    """A small tree of ``kind`` (``carla`` or ``drivesim``) in the cache folder, written on first use."""
    if kind not in ("carla", "drivesim"):
        raise ValueError(f"kind must be carla or drivesim, got {kind!r}")
    path = cache_root() / "vrbench" / "example-v1" / kind
    if not path.is_dir():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{kind}.", dir=path.parent))
        try:
            (write_carla_tree if kind == "carla" else write_drivesim_tree)(tmp)
            tmp.rename(path)
        except OSError:
            if not path.is_dir():  # another process may have won the race
                raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return path
