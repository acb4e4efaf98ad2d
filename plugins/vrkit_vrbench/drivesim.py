"""The paper's DRIVE Sim viewpoint data: DriveWorks rig JSON, cuboid labels, the 11 test viewpoints.

Layout (as released)::

    ROOT/frames/SESSION/camera_front_wide_120fov_IDX/rgb_jpeg_rectified/*.jpeg          (50 deg pinhole)
    ROOT/frames/SESSION/camera_front_wide_120fov_IDX/rgb_half_jpeg-100-xavierisp/*.jpeg (raw f-theta)
    ROOT/sql_template/features/SESSION/camera_front_wide_120fov_IDX/*.json               (labels per frame)
    ROOT/sql_template/session_rigs/SESSION.json                                         (DriveWorks rig)

Convention:
    The rig JSON gives the camera's ``nominalSensor2Rig_FLU`` ``t`` (metres) and ``roll-pitch-yaw``
    (degrees, extrinsic x-y-z, i.e. ``R = Rz(yaw) Ry(pitch) Rx(roll)``) in the vehicle's FLU frame
    (= vrkit's ego frame), plus optional ``correction_sensor_R_FLU`` / ``correction_rig_T``;
    camera axes are OpenCV's (``sensor_to_FLU = OPENCV_TO_EGO``). A right-handed turn about +y
    (left) tips the optical axis *down*, so DriveWorks' +pitch is vrkit's -pitch. The viewpoint
    table of the release adds its pitch to the rig's pitch, its height to ``t.z`` and its depth
    to ``t.x``; therefore viewpoints 7, 8, 9 (``+5, +10, +10`` in the table) look *down*, as the
    README says, and the code comment "positive pitch looks up" is wrong. vrkit's deltas below
    are in vrkit's convention.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from vrkit.data.boxes import Boxes3D
from vrkit.errors import DataError, RigError
from vrkit.geometry.transforms import OPENCV_TO_EGO, make_transform, rotation_x, rotation_y, rotation_z
from vrkit.rig import CameraSpec, FThetaModel, PinholeModel

__all__ = [
    "DRIVESIM_VIEWPOINTS",
    "RELEASE_TABLE",
    "SENSOR",
    "CAMERA_FOLDER",
    "read_rig_sensor",
    "sensor_pose",
    "ftheta_camera",
    "rectified_camera",
    "read_labels",
]

SENSOR = "camera:front:wide:120fov"
CAMERA_FOLDER = "camera_front_wide_120fov"
RECTIFIED = "rgb_jpeg_rectified"
RAW = "rgb_half_jpeg-100-xavierisp"

#: The release's table (``drivesim.py``): idx -> (pitch deg added to the rig's DriveWorks pitch,
#: height m added to t.z, depth m added to t.x).
RELEASE_TABLE: Mapping[int, tuple[float, float, float]] = {
    0: (0.0, 0.0, 0.0),
    2: (0.0, 0.0, 1.5),
    3: (0.0, 0.2, 0.0),
    4: (0.0, 0.4, 0.0),
    5: (0.0, 0.6, 0.0),
    6: (0.0, 0.8, 0.0),
    7: (5.0, 0.0, 0.0),
    8: (10.0, 0.0, 0.0),
    9: (10.0, 0.6, 0.0),
    10: (-5.0, 0.0, 0.0),
    11: (-10.0, 0.0, 0.0),
}

#: The same viewpoints in vrkit's convention (degrees, + looks up; metres): idx -> deltas.
DRIVESIM_VIEWPOINTS: Mapping[int, Mapping[str, float]] = {
    idx: {k: v for k, v in (("pitch", -p), ("height", h), ("depth", d)) if v != 0.0}
    for idx, (p, h, d) in RELEASE_TABLE.items()
}

_FOLDER = re.compile(rf"^{CAMERA_FOLDER}_(\d+)$")


def parse_camera_folder(name: str, *, where: str) -> int:
    m = _FOLDER.match(name)
    if not m:
        raise DataError(f"{where}: folder name {name!r} does not parse; expected {CAMERA_FOLDER}_<idx>")
    idx = int(m.group(1))
    if idx not in RELEASE_TABLE:
        raise DataError(
            f"{where}: no known viewpoint for {name!r}; the release defines idx {', '.join(map(str, RELEASE_TABLE))}"
        )
    return idx


def _load(path: Path) -> Any:
    try:
        with open(path) as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except OSError as err:
        raise DataError(f"{path}: cannot read: {err.strerror or err}") from None
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}") from None


def read_rig_sensor(path: Path, sensor: str = SENSOR) -> dict:
    """The sensor called ``sensor`` in a DriveWorks rig JSON (``{"rig": {"sensors": [...]}}``)."""
    data = _load(path)
    try:
        sensors = data["rig"]["sensors"]
    except (KeyError, TypeError):
        raise DataError(f"{path}: expected a DriveWorks rig with rig.sensors") from None
    names = [s.get("name") for s in sensors if isinstance(s, dict)]
    for s in sensors:
        if isinstance(s, dict) and s.get("name") == sensor:
            return s
    raise DataError(f"{path}: rig has no sensor {sensor!r}; sensors: {', '.join(map(str, names)) or '(none)'}")


def _rpy(value: Any, where: str) -> np.ndarray:
    try:
        rpy = np.asarray([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: expected 3 numbers, got {value!r:.60}") from None
    if rpy.shape != (3,):
        raise DataError(f"{where}: expected 3 numbers, got {len(rpy)}")
    return rpy


def _rotation(rpy_deg: np.ndarray) -> np.ndarray:
    r, p, y = np.radians(rpy_deg)
    return rotation_z(y) @ rotation_y(p) @ rotation_x(r)


def sensor_pose(sensor: Mapping, *, pitch: float = 0.0, height: float = 0.0, depth: float = 0.0, where: str) -> np.ndarray:
    """``sensor_to_ego`` (4x4) of a DriveWorks camera, with the release's viewpoint offsets added.

    ``pitch`` (degrees, DriveWorks sign: + looks down) is added to the nominal roll-pitch-yaw,
    ``height`` and ``depth`` (metres) to the nominal ``t`` z and x, before the corrections apply.
    """
    try:
        nominal = sensor["nominalSensor2Rig_FLU"]
        t = _rpy(nominal["t"], f"{where}: nominalSensor2Rig_FLU.t")
        rpy = _rpy(nominal["roll-pitch-yaw"], f"{where}: nominalSensor2Rig_FLU.roll-pitch-yaw")
    except (KeyError, TypeError):
        raise DataError(f"{where}: expected nominalSensor2Rig_FLU with t and roll-pitch-yaw") from None
    rpy = rpy + np.array([0.0, pitch, 0.0])
    t = t + np.array([depth, 0.0, height])
    R = _rotation(rpy)
    if "correction_sensor_R_FLU" in sensor:
        corr = sensor["correction_sensor_R_FLU"]
        R = R @ _rotation(_rpy(corr.get("roll-pitch-yaw") if isinstance(corr, Mapping) else None,
                               f"{where}: correction_sensor_R_FLU.roll-pitch-yaw"))
    if "correction_rig_T" in sensor:
        t = t + _rpy(sensor["correction_rig_T"], f"{where}: correction_rig_T")
    return make_transform(R @ OPENCV_TO_EGO, t)


def _prop(props: Mapping, key: str, where: str) -> float:
    try:
        return float(props[key])
    except (KeyError, TypeError, ValueError):
        raise DataError(f"{where}: properties.{key}: expected a number, got {props.get(key)!r:.40}") from None


def ftheta_camera(sensor: Mapping, pose: np.ndarray, width: int, height: int, *, name: str, where: str) -> CameraSpec:
    """The raw f-theta camera, its calibration (given at the rig's size) scaled to ``width x height``.

    The field of view is the angle the backward polynomial reaches at the farthest image corner.
    """
    props = sensor.get("properties") or {}
    if str(props.get("Model", "")).lower() != "ftheta":
        raise DataError(f"{where}: properties.Model: expected 'ftheta', got {props.get('Model')!r}")
    if "bw-poly" in props:
        poly_text = props["bw-poly"]
    elif "polynomial" in props:
        if props.get("polynomial-type", "pixeldistance-to-angle") != "pixeldistance-to-angle":
            raise DataError(f"{where}: properties.polynomial-type: only pixeldistance-to-angle is supported")
        poly_text = props["polynomial"]
    else:
        raise DataError(f"{where}: properties: expected bw-poly or polynomial (pixel distance -> angle)")
    try:
        poly = [float(v) for v in str(poly_text).split()]
    except ValueError:
        raise DataError(f"{where}: properties: the polynomial must be numbers separated by spaces") from None
    cx, cy = _prop(props, "cx", where), _prop(props, "cy", where)
    w0, h0 = int(_prop(props, "width", where)), int(_prop(props, "height", where))
    corner = max(math.hypot(u - cx, v - cy) for u in (0.0, w0 - 1.0) for v in (0.0, h0 - 1.0))
    theta = float(np.polynomial.Polynomial(poly)(corner))
    try:
        model = FThetaModel(cx, cy, tuple(poly), min(2 * theta, 2 * math.pi))
        cam = CameraSpec(name, w0, h0, model, pose)
        return cam.resized(width, height) if (width, height) != (w0, h0) else cam
    except RigError as err:
        raise DataError(f"{where}: {err}") from None


def rectified_camera(pose: np.ndarray, width: int, height: int, fov_deg: float, *, name: str) -> CameraSpec:
    """The 50 degree pinhole the release rectified to: ``f = (W/2) / tan(fov/2)``, centre ``(W/2, H/2)``."""
    f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    return CameraSpec(name, width, height, PinholeModel(f, f, width / 2, height / 2), pose)


def _attributes(item: Mapping, where: str) -> tuple[Mapping | None, float | None]:
    data = item.get("data")
    if isinstance(data, str):
        try:
            data = json.loads(data)
        except json.JSONDecodeError:
            raise DataError(f"{where}: a label's data is not valid JSON") from None
    try:
        attrs = data["shape2d"]["attributes"]
    except (KeyError, TypeError):
        raise DataError(f"{where}: expected each label's data to have shape2d.attributes") from None
    cuboid, ratio = None, None
    for a in attrs:
        if a.get("name") == "occlusion_ratio":
            try:
                ratio = float(a.get("numerical"))
            except (TypeError, ValueError):
                ratio = math.nan
            if not 0.0 <= ratio <= 1.0:  # NaN too: it would drop the box without a word
                raise DataError(f"{where}: occlusion_ratio is {a.get('numerical')!r}; expected a number in [0, 1]")
        elif a.get("name") == "cuboid3d_rig":
            cuboid = a.get("cuboid3d")
    return cuboid, ratio


#: How a cuboid's ``orientation`` x, y, z map to rotations. ``released``: x is yaw, y pitch, z
#: roll, as the release's loader reads them; ``axes``: x, y, z are roll, pitch, yaw about x, y, z.
ORIENTATIONS = ("released", "axes")


def read_labels(
    path: Path,
    *,
    categories: Mapping[str, str],
    max_occlusion: float = 0.5,
    orientation: str = "released",
) -> Boxes3D:
    """Boxes (ego = rig FLU frame) of one frame's label JSON, filtered as the release does.

    Keeps ``SHAPE2D`` labels whose ``label_name`` is a key of ``categories`` (mapped to vrkit
    category names) and whose ``occlusion_ratio`` is below ``max_occlusion`` (a box without one is
    kept). ``visibility = 1 - occlusion_ratio``. Cuboids: centre, dimensions (x = length,
    y = width, z = height, metres) and orientation in degrees, rotation ``Rz(yaw) Ry(pitch) Rx(roll)``.
    """
    items = _load(path)
    if not isinstance(items, list):
        raise DataError(f"{path}: expected a JSON list of labels")
    centers, sizes, rots, cats, vis = [], [], [], [], []
    for k, item in enumerate(items):
        if not isinstance(item, Mapping) or item.get("label_family") != "SHAPE2D":
            continue
        name = item.get("label_name")
        if name not in categories:
            continue
        cuboid, ratio = _attributes(item, f"{path}: label {k}")
        if cuboid is None or (ratio is not None and not ratio < max_occlusion):
            continue
        try:
            c = [float(cuboid["center"][a]) for a in "xyz"]
            d = [float(cuboid["dimensions"][a]) for a in "xyz"]
            o = [float(cuboid["orientation"][a]) for a in "xyz"]
        except (KeyError, TypeError, ValueError):
            raise DataError(f"{path}: label {k}: cuboid3d_rig needs center, dimensions and orientation x, y, z") from None
        if not all(math.isfinite(v) for v in (*c, *d, *o)):
            raise DataError(f"{path}: label {k}: cuboid3d_rig center, dimensions and orientation must be finite numbers, "
                            f"got center {c}, dimensions {d}, orientation {o}")
        yaw, pitch, roll = (o[0], o[1], o[2]) if orientation == "released" else (o[2], o[1], o[0])
        centers.append(c)
        sizes.append(d)
        rots.append(_rotation(np.array([roll, pitch, yaw])))
        cats.append(categories[name])
        vis.append(1.0 - ratio if ratio is not None else 1.0)
    if not centers:
        return Boxes3D.empty()
    try:
        return Boxes3D(
            torch.tensor(centers, dtype=torch.float64),
            torch.tensor(sizes, dtype=torch.float64),
            torch.from_numpy(np.stack(rots)),
            category=tuple(cats),
            visibility=torch.tensor(vis, dtype=torch.float64).clamp(0.0, 1.0),
        )
    except Exception as err:
        raise DataError(f"{path}: {err}") from None
