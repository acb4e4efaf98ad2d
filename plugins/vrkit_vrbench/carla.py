"""The paper's CARLA viewpoint data: folder names, ``info.json``, ``nusccalib.json``, boxes.

Layout (one folder per viewpoint, as the release's tarballs unpack)::

    ROOT/nusccalib.json                     (ships with NVlabs/viewpoint-robustness; or pass calibration=)
    ROOT/pitch0/home/carla/town03/.../info.json, 0000_00.jpg, 0001_00.jpg, ...   train split
    ROOT/pitch0/home/carla/town05/...                                            test split
    ROOT/pitch-4/..., ROOT/yaw16/..., ROOT/height15/..., ROOT/pitch_height-8_12/...

``VIEWPOINT/TOWN`` (without ``home/carla``) is accepted too. Every folder below a town folder that
holds images ``NNNN_CC.jpg|png`` (frame number, camera index, 00 = CAM_FRONT) is an *episode* and
needs its own ``info.json`` with ``scene_calib`` (a key of ``nusccalib.json``), ``cam_adjust``
(per camera ``{fov, yaw, pitch, height}``) and ``boxes`` (per frame number, a list of 8-corner
boxes in CARLA's vehicle frame).

Convention:
    CARLA's vehicle frame is left-handed (x forward, y right, z up): vrkit negates y for points,
    box corners and camera translations, and CARLA yaw (+ turns right, clockwise seen from above)
    becomes vrkit yaw with the opposite sign. CARLA pitch + looks up, like vrkit's. Each camera
    is the nuScenes camera of ``nusccalib.json`` (level, at its yaw and translation) perturbed by
    ``cam_adjust`` with :func:`vrkit.rig.perturb_pose`, so yaw and pitch compose (the released
    loader dropped yaw whenever pitch was non-zero). Intrinsics: square pixels, horizontal field
    of view ``fov + cam_adjust.fov``, principal point at the image centre ``((W-1)/2, (H-1)/2)``.
    Folder names give pitch and yaw in degrees and height (and depth) in inches (README); the
    signs and units actually used are resolved by comparing names with ``info.json``
    (:func:`resolve_conventions`).
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from vrkit.data.boxes import Boxes3D
from vrkit.errors import DataError
from vrkit.rig import CameraSpec, PinholeModel, level_pose, perturb_pose

__all__ = [
    "CARLA_CAMERAS",
    "INCH",
    "Conventions",
    "parse_viewpoint_name",
    "read_calibration",
    "read_boxes",
    "boxes_from_corners",
    "resolve_conventions",
    "carla_camera",
]

#: Camera index in the file names of the release (``NNNN_CC.jpg``).
CARLA_CAMERAS = {
    "CAM_FRONT": 0,
    "CAM_FRONT_RIGHT": 1,
    "CAM_BACK_RIGHT": 2,
    "CAM_BACK": 3,
    "CAM_BACK_LEFT": 4,
    "CAM_FRONT_LEFT": 5,
}
INCH = 0.0254
_NAME_KINDS = ("pitch", "yaw", "height", "depth")
_ANGLES = ("pitch", "yaw")
_NUMBER = r"[+-]?\d+(?:\.\d+)?"
_NAME = re.compile(rf"^(?P<kinds>[a-z]+(?:_[a-z]+)*)(?P<values>{_NUMBER}(?:_{_NUMBER})*)$")
_IMAGE = re.compile(r"^(\d+)_(\d+)\.(jpg|jpeg|png)$", re.IGNORECASE)
#: info.json files larger than this are scanned for their calibration instead of parsed whole.
SCAN_BYTES = 2_000_000


def parse_viewpoint_name(name: str, *, where: str | None = None) -> dict[str, float]:
    """The change a folder name describes, in its own units (degrees; inches for height, depth).

    Example:
        >>> parse_viewpoint_name("pitch_height-8_12")
        {'pitch': -8.0, 'height': 12.0}
        >>> parse_viewpoint_name("yaw16")
        {'yaw': 16.0}
    """
    expected = "expected a CARLA viewpoint name such as pitch-4, yaw16, height15 or pitch_height-8_12"
    m = _NAME.match(name)
    if not m:
        raise DataError(f"{where or name}: folder name {name!r} does not parse; {expected}")
    kinds = m.group("kinds").split("_")
    values = re.findall(_NUMBER, m.group("values"))
    if len(kinds) != len(values) or len(set(kinds)) != len(kinds) or any(k not in _NAME_KINDS for k in kinds):
        raise DataError(
            f"{where or name}: folder name {name!r} does not parse ({len(kinds)} names, {len(values)} values, "
            f"names among {', '.join(_NAME_KINDS)}); {expected}"
        )
    return {k: float(v) for k, v in zip(kinds, values)}


def _scan_key(text: str, key: str, path: Path) -> Any:
    m = re.search(rf'"{key}"\s*:\s*', text)
    if m is None:
        return None
    try:
        value, _ = json.JSONDecoder().raw_decode(text, m.end())
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: invalid JSON in {key!r}: {err.msg} at character {err.pos}") from None
    return value


def _load_json(path: Path) -> Any:
    try:
        with open(path) as fh:
            return json.load(fh)
    except OSError as err:
        raise DataError(f"{path}: cannot read: {err.strerror or err}") from None
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}") from None


def read_calibration(info: Path) -> tuple[str, dict | None]:
    """``(scene_calib, cam_adjust or None)`` of an ``info.json``, without parsing its boxes when large."""
    try:
        size = info.stat().st_size
    except OSError:
        raise DataError(f"{info}: missing info.json (each CARLA episode folder needs one next to its images)") from None
    if size > SCAN_BYTES:
        text = info.read_text()
        scene, adjust = _scan_key(text, "scene_calib", info), _scan_key(text, "cam_adjust", info)
    else:
        data = _load_json(info)
        if not isinstance(data, dict):
            raise DataError(f"{info}: expected a JSON object with scene_calib, cam_adjust and boxes")
        scene, adjust = data.get("scene_calib"), data.get("cam_adjust")
    if not isinstance(scene, str):
        raise DataError(f"{info}: scene_calib: expected the name of a nusccalib.json scene, got {scene!r:.60}")
    if adjust is not None and not isinstance(adjust, dict):
        raise DataError(f"{info}: cam_adjust: expected a mapping camera -> {{fov, yaw, pitch, height}}, got {adjust!r:.60}")
    return scene, adjust


@functools.lru_cache(maxsize=4)
def _boxes_cached(path: str, mtime_ns: int) -> dict[int, np.ndarray]:
    data = _load_json(Path(path))
    boxes = data.get("boxes") if isinstance(data, dict) else None
    if isinstance(boxes, list):
        items = enumerate(boxes)
    elif isinstance(boxes, dict):
        try:
            items = [(int(k), v) for k, v in boxes.items()]
        except ValueError:
            raise DataError(f"{path}: boxes: expected frame numbers as keys") from None
    else:
        raise DataError(f"{path}: boxes: expected a list (or mapping) of per-frame box lists, got {type(boxes).__name__}")
    out = {}
    for frame, value in items:
        if value is None:
            continue
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise DataError(f"{path}: boxes[{frame}]: expected a list of 8-corner boxes of numbers") from None
        corners = _corner_array(arr, f"{path}: boxes[{frame}]")
        bad = np.flatnonzero(~np.isfinite(corners).all(axis=(1, 2)))
        if len(bad):
            raise DataError(f"{path}: boxes[{frame}]: box {int(bad[0])} has a non-finite corner; expected numbers")
        out[int(frame)] = corners
    return out


def _corner_array(arr: np.ndarray, where: str) -> np.ndarray:
    """``[M, 8, 3]`` corners from ``[M, 3|4, 8]`` (the release: rows x, y, z[, 1]) or ``[M, 8, 3|4]``."""
    if arr.size == 0:
        return np.zeros((0, 8, 3))
    if arr.ndim == 3 and arr.shape[1] in (3, 4) and arr.shape[2] == 8:
        return np.ascontiguousarray(arr[:, :3, :].transpose(0, 2, 1))
    if arr.ndim == 3 and arr.shape[1] == 8 and arr.shape[2] in (3, 4):
        return np.ascontiguousarray(arr[:, :, :3])
    raise DataError(f"{where}: expected boxes of 8 corners as [3, 8] or [8, 3] numbers, got shape {list(arr.shape)}")


def read_boxes(info: Path) -> dict[int, np.ndarray]:
    """Per frame number, the ``[M, 8, 3]`` box corners of an ``info.json`` (CARLA frame, cached)."""
    return _boxes_cached(str(info), info.stat().st_mtime_ns)


def boxes_from_corners(corners: np.ndarray, *, category: str = "vehicle.car", where: str = "boxes") -> Boxes3D:
    """vrkit boxes (ego frame) from the release's 8-corner boxes in CARLA's left-handed frame.

    The release's corner order: ``c0 - c1`` runs along the length, ``c1 - c2`` along the width and
    ``c4 - c0`` along the height; the centre is ``(c2 + c4) / 2``. Corners are mirrored (y
    negated) first, and the box's y axis is taken as ``z x x`` so the rotation is proper whatever
    the handedness of the corner order.

    Args:
        corners: ``[M, 8, 3]`` in CARLA's vehicle frame (x forward, y right, z up).
    """
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 8, 3)
    if len(corners) == 0:
        return Boxes3D.empty()
    q = corners * np.array([1.0, -1.0, 1.0])
    length = q[:, 0] - q[:, 1]
    width = q[:, 1] - q[:, 2]
    height = q[:, 4] - q[:, 0]
    sizes = np.stack([np.linalg.norm(v, axis=-1) for v in (length, width, height)], -1)
    if (sizes <= 1e-6).any():
        k = int(np.nonzero((sizes <= 1e-6).any(-1))[0][0])
        raise DataError(f"{where}: box {k} has a zero-length edge; expected 8 distinct corners")
    x = length / sizes[:, :1]
    w = width / sizes[:, 1:2]
    z = height / sizes[:, 2:3]
    dots = np.abs(np.stack([(x * w).sum(-1), (x * z).sum(-1), (w * z).sum(-1)], -1))
    if (dots > 1e-3).any():
        k = int(np.nonzero((dots > 1e-3).any(-1))[0][0])
        raise DataError(f"{where}: box {k}: corners do not form a rectangular box (edges not perpendicular)")
    y = np.cross(z, x)
    rotation = np.stack([x, y, z], -1)
    center = (q[:, 2] + q[:, 4]) / 2
    m = len(corners)
    return Boxes3D(
        torch.from_numpy(center), torch.from_numpy(sizes), torch.from_numpy(rotation), category=(category,) * m
    )


@dataclass(frozen=True)
class Conventions:
    """How the folder names relate to ``info.json``, resolved from the data.

    Args:
        pitch_sign: +1 when a folder name's pitch has the sign of ``cam_adjust.pitch`` (CARLA's:
            + looks up), -1 when it is the opposite.
        yaw_sign: the same for yaw (CARLA's: + turns right).
        info_height_unit: metres per unit of ``cam_adjust.height`` (1.0: metres; 0.0254: inches).
        evidence: the folders each conclusion was drawn from.
    """

    pitch_sign: int = 1
    yaw_sign: int = 1
    info_height_unit: float = 1.0
    evidence: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "pitch_sign": self.pitch_sign,
            "yaw_sign": self.yaw_sign,
            "info_height_unit": "m" if self.info_height_unit == 1.0 else "inch",
            "name_height_unit": "inch",
            "evidence": {k: list(v) for k, v in self.evidence.items()},
        }


def _front_adjust(adjust: Mapping | None, camera: str) -> Mapping | None:
    if adjust is None:
        return None
    value = adjust.get(camera)
    return value if isinstance(value, Mapping) else None


def resolve_conventions(
    names: Mapping[str, Mapping[str, float]], adjusts: Mapping[str, Mapping | None], *, camera: str = "CAM_FRONT"
) -> Conventions:
    """Compare each folder's name with its ``info.json`` ``cam_adjust`` and decide signs and units.

    For every folder whose name changes pitch (yaw) by ``a`` and whose ``cam_adjust`` says ``v``:
    ``v = a`` votes for sign +1, ``v = -a`` for -1. For height: ``v = 0.0254 a`` means
    ``info.json`` is in metres (names in inches), ``v = a`` that it is in inches too. A value that
    fits neither, a quantity ``info.json`` changes but the name does not, or folders voting both
    ways is a :class:`DataError` naming the folders. Without evidence the defaults are +1, +1 and
    metres, what the released loader assumed.

    Args:
        names: folder -> :func:`parse_viewpoint_name` of it.
        adjusts: folder -> its ``cam_adjust`` (None when ``info.json`` has none).
    """
    votes: dict[str, dict[float, list[str]]] = {"pitch": {}, "yaw": {}, "height": {}}
    for folder, named in names.items():
        adjust = _front_adjust(adjusts.get(folder), camera)
        if adjust is None:
            continue
        for kind in ("pitch", "yaw", "height"):
            if kind not in adjust:
                continue
            try:
                v = float(adjust[kind])
            except (TypeError, ValueError):
                raise DataError(f"{folder}: info.json cam_adjust.{camera}.{kind}: expected a number, got {adjust[kind]!r:.40}") from None
            a = named.get(kind, 0.0)
            if a == 0.0:
                if abs(v) > 1e-6:
                    raise DataError(
                        f"{folder}: info.json cam_adjust.{camera}.{kind} is {v:g} but the folder name changes no {kind}"
                    )
                continue
            ratio = v / a
            if kind == "height":
                options = {1.0: INCH, INCH: 1.0}  # ratio -> metres per info.json unit
                unit = next((u for r, u in options.items() if math.isclose(ratio, r, rel_tol=1e-2)), None)
                if unit is None:
                    raise DataError(
                        f"{folder}: info.json cam_adjust.{camera}.height is {v:g}, which is neither {a:g} in "
                        f"(inches) nor {a * INCH:.4g} m for the folder name's height{a:g}"
                    )
                votes["height"].setdefault(unit, []).append(folder)
            else:
                sign = next((s for s in (1, -1) if math.isclose(ratio, s, rel_tol=1e-3)), None)
                if sign is None:
                    raise DataError(
                        f"{folder}: info.json cam_adjust.{camera}.{kind} is {v:g}, expected {a:g} or {-a:g} "
                        f"from the folder name"
                    )
                votes[kind].setdefault(float(sign), []).append(folder)
    resolved: dict[str, float] = {}
    for kind, found in votes.items():
        if len(found) > 1:
            (x, fx), (y, fy) = list(found.items())[:2]
            raise DataError(
                f"folders disagree on the {kind} convention: {fx[0]} says {x:g}, {fy[0]} says {y:g} "
                f"(info.json against folder name)"
            )
        if found:
            resolved[kind] = next(iter(found))
    return Conventions(
        pitch_sign=int(resolved.get("pitch", 1)),
        yaw_sign=int(resolved.get("yaw", 1)),
        info_height_unit=float(resolved.get("height", 1.0)),
        evidence={k: tuple(sorted(f for fs in v.values() for f in fs)) for k, v in votes.items()},
    )


def viewpoint_values(
    named: Mapping[str, float], adjust: Mapping | None, conventions: Conventions, camera: str
) -> dict[str, float]:
    """CARLA-convention values of one camera: pitch, yaw, fov (degrees), height, depth (metres).

    ``info.json`` wins; a quantity it lacks comes from the folder name with the resolved sign.
    """
    adj = _front_adjust(adjust, camera) or {}
    out = {}
    signs = {"pitch": conventions.pitch_sign, "yaw": conventions.yaw_sign}
    for kind in _ANGLES:
        out[kind] = float(adj[kind]) if kind in adj else signs[kind] * named.get(kind, 0.0)
    out["height"] = float(adj["height"]) * conventions.info_height_unit if "height" in adj else named.get("height", 0.0) * INCH
    out["depth"] = float(adj["depth"]) * conventions.info_height_unit if "depth" in adj else named.get("depth", 0.0) * INCH
    out["fov"] = float(adj.get("fov", 0.0) or 0.0)
    return out


def carla_camera(
    name: str, calib: Mapping, values: Mapping[str, float], width: int, height: int, *, where: str
) -> CameraSpec:
    """One camera from its ``nusccalib.json`` entry ``{fov, yaw, trans}`` and its viewpoint values."""
    try:
        fov = float(calib["fov"]) + values["fov"]
        cal_yaw = float(calib["yaw"])
        t = [float(v) for v in calib["trans"]]
    except (KeyError, TypeError, ValueError):
        raise DataError(f"{where}: expected {{fov, yaw, trans: [x, y, z]}} for {name}, got {dict(calib)!r:.80}") from None
    if len(t) != 3 or not 0 < fov < 180:
        raise DataError(f"{where}: {name}: expected 3 translation values and a field of view in (0, 180), got {t}, {fov}")
    base = level_pose(t[0], -t[1], t[2], yaw_deg=-cal_yaw)
    pose = perturb_pose(
        base,
        yaw=-math.radians(values["yaw"]),
        pitch=math.radians(values["pitch"]),
        height=values["height"],
        depth=values["depth"],
    )
    f = width / (2.0 * math.tan(math.radians(fov) / 2.0))
    return CameraSpec(name, width, height, PinholeModel(f, f, (width - 1) / 2, (height - 1) / 2), pose)


def vrkit_deltas(values: Mapping[str, float], source: Mapping[str, float]) -> dict[str, float]:
    """Viewpoint deltas in vrkit's convention (radians, metres) relative to the source values."""
    d = {
        "yaw": -math.radians(values["yaw"] - source["yaw"]),
        "pitch": math.radians(values["pitch"] - source["pitch"]),
        "height": values["height"] - source["height"],
        "depth": values["depth"] - source["depth"],
    }
    return {k: v for k, v in d.items() if abs(v) > 1e-12}


def find_town(viewpoint: Path, town: str) -> Path | None:
    """``VIEWPOINT/home/carla/TOWN`` (the release) or ``VIEWPOINT/TOWN``, if it exists."""
    for candidate in (viewpoint / "home" / "carla" / town, viewpoint / town):
        if candidate.is_dir():
            return candidate
    return None


def find_episodes(town_dir: Path, cameras: Sequence[str]) -> list[tuple[Path, list[int], dict[int, tuple[Path, ...]]]]:
    """Every folder below ``town_dir`` holding frames: ``(folder, sorted frame numbers, images)``.

    A frame counts when an image exists for each of ``cameras``; a folder with images needs an
    ``info.json``.
    """
    wanted = {CARLA_CAMERAS[c]: k for k, c in enumerate(cameras)}
    out = []
    for folder, dirs, files in os.walk(town_dir):
        dirs.sort()
        found: dict[int, dict[int, str]] = {}
        for f in files:
            m = _IMAGE.match(f)
            if m and int(m.group(2)) in wanted:
                found.setdefault(int(m.group(1)), {})[int(m.group(2))] = f
        if not found:
            continue
        path = Path(folder)
        if "info.json" not in files:
            raise DataError(f"{path}: missing info.json (each CARLA episode folder needs one next to its images)")
        frames = sorted(i for i, cams in found.items() if len(cams) == len(wanted))
        images = {
            i: tuple(path / found[i][cam] for cam in sorted(wanted, key=wanted.get)) for i in frames
        }
        out.append((path, frames, images))
    return out
