"""Named rigs, and ``load_rig``: one function turning a preset name, a file or a mapping into a RigSpec.

Sources of the numbers:
    ``nuscenes_front`` / ``nuscenes_6cam``: intrinsics and translations from the nuScenes v1.0
    ``calibrated_sensor`` table (the calibration shared by the v1.0-mini scenes), rounded to
    1 mm and 0.001 px. The rotations are *idealised*: each camera is level (no pitch or roll) at
    its nominal yaw (0, +-55, +-110, 180 degrees), i.e. ``Rz(yaw) @ OPENCV_TO_EGO``, so a
    perturbation test sees exact angles. The real cameras are tilted by well under one degree.
    ``drivesim_ftheta_front``: an illustrative 120-degree f-theta front camera in the style of a
    DRIVE Sim / DriveWorks rig (backward polynomial pixels -> radians); not a real calibration.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from vrkit.errors import ConfigError
from vrkit.geometry.transforms import OPENCV_TO_EGO, make_transform, rotation_z
from vrkit.rig import _parse
from vrkit.rig.camera import CameraSpec
from vrkit.rig.models import FThetaModel, PinholeModel
from vrkit.rig.rig import RigSpec, deltas_to_code

__all__ = ["preset", "PRESET_NAMES", "load_rig", "level_pose"]


def level_pose(x: float, y: float, z: float, yaw_deg: float = 0.0) -> np.ndarray:
    """``sensor_to_ego`` of a level camera at ``(x, y, z)`` looking ``yaw_deg`` left of ego +x."""
    return make_transform(rotation_z(math.radians(yaw_deg)) @ OPENCV_TO_EGO, np.array([x, y, z], dtype=np.float64))


# name, (x, y, z) metres, nominal yaw (deg), (f, cx, cy) px; all 1600x900, fx = fy.
_NUSCENES = (
    ("CAM_FRONT_LEFT", (1.524, 0.495, 1.509), 55.0, (1272.598, 826.615, 479.752)),
    ("CAM_FRONT", (1.701, 0.016, 1.511), 0.0, (1266.417, 816.267, 491.507)),
    ("CAM_FRONT_RIGHT", (1.551, -0.493, 1.496), -55.0, (1260.847, 807.968, 495.334)),
    ("CAM_BACK_LEFT", (1.036, 0.485, 1.591), 110.0, (1256.741, 792.113, 492.776)),
    ("CAM_BACK", (0.028, 0.003, 1.579), 180.0, (809.221, 829.220, 481.778)),
    ("CAM_BACK_RIGHT", (1.015, -0.481, 1.562), -110.0, (1259.514, 807.253, 501.196)),
)


def _nuscenes_camera(row) -> CameraSpec:
    name, xyz, yaw, (f, cx, cy) = row
    return CameraSpec(name, 1600, 900, PinholeModel(f, f, cx, cy), level_pose(*xyz, yaw_deg=yaw))


def _nuscenes_front() -> RigSpec:
    return RigSpec("nuscenes_front", (_nuscenes_camera(_NUSCENES[1]),))


def _nuscenes_6cam() -> RigSpec:
    return RigSpec("nuscenes_6cam", tuple(_nuscenes_camera(r) for r in _NUSCENES))


def _drivesim_ftheta_front() -> RigSpec:
    # 1920x1080, principal point at the image centre; theta(960 px) = 59.6 deg and 60 deg at 965.8 px,
    # so the 120-degree field of view spans the image width (the vertical extent is cut by the sensor).
    model = FThetaModel(cx=959.5, cy=539.5, bw_poly=(0.0, 1.0e-3, 1.0e-8, 8.0e-11), max_fov=math.radians(120.0))
    cam = CameraSpec("CAM_FRONT_WIDE", 1920, 1080, model, level_pose(1.70, 0.0, 1.50))
    return RigSpec("drivesim_ftheta_front", (cam,))


_PRESETS: dict[str, Callable[[], RigSpec]] = {
    "nuscenes_front": _nuscenes_front,
    "nuscenes_6cam": _nuscenes_6cam,
    "drivesim_ftheta_front": _drivesim_ftheta_front,
}
#: Names accepted by :func:`preset`.
PRESET_NAMES: tuple[str, ...] = tuple(_PRESETS)


def preset(name: str) -> RigSpec:
    """A built-in rig by name (see :data:`PRESET_NAMES`).

    Example:
        >>> preset("nuscenes_front").camera("CAM_FRONT").width
        1600
    """
    if name not in _PRESETS:
        raise ConfigError(f"unknown rig preset {name!r}{_parse.closest(str(name), PRESET_NAMES)}; known presets: {', '.join(PRESET_NAMES)}")
    return _PRESETS[name]()


_RECIPE_KEYS = ("preset", "file", "name", "perturb", "resize", "crop")


def load_rig(spec: Any, *, file: str | None = None, key: str | None = None) -> RigSpec:
    """Resolve what a recipe or the CLI says a rig is.

    Args:
        spec: a :class:`RigSpec` (returned as is); a preset name; a path to a rig YAML (relative
            paths are relative to ``file``'s folder when ``file`` is given); an inline rig mapping
            (the rig-file form); or a recipe mapping ``{preset: NAME | file: PATH, perturb: {pitch:
            10, height: 0.2, ...}, resize: [w, h], crop: [left, top, w, h], name: NEW_NAME}`` in recipe
            units (degrees, metres); ``crop`` applies after ``resize``.
        file, key: where ``spec`` came from, for error messages.

    Example:
        >>> rig = load_rig({"preset": "nuscenes_front", "perturb": {"pitch": 10}, "resize": [352, 198]})
        >>> rig.name, rig.cameras[0].width
        ('nuscenes_front@pitch+10', 352)
    """
    if isinstance(spec, RigSpec):
        return spec
    if isinstance(spec, (str, os.PathLike)):
        return _named_or_file(spec, file=file, key=key)
    if isinstance(spec, Mapping):
        if not any(k in spec for k in ("preset", "file")):
            return RigSpec.from_dict(spec, file=file, key=key)
        _parse.check_keys(spec, allowed=_RECIPE_KEYS, file=file, key=key)
        if "preset" in spec and "file" in spec:
            raise ConfigError("give either preset or file, not both", file=file, key=key)
        if "preset" in spec:
            name = _parse.string(spec["preset"], file=file, key=_parse.join(key, "preset"))
            try:
                rig = preset(name)
            except ConfigError as err:
                raise ConfigError(err.message, file=file, key=_parse.join(key, "preset")) from None
        else:
            path = _parse.string(spec["file"], file=file, key=_parse.join(key, "file"))
            rig = RigSpec.load(_resolve(path, file))
        if "resize" in spec:
            size = _parse.numbers(spec["resize"], length=2, file=file, key=_parse.join(key, "resize"))
            w, h = (_parse.integer(v, file=file, key=_parse.join(_parse.join(key, "resize"), i), positive=True) for i, v in enumerate(size))
            rig = rig.resized(w, h)
        if "crop" in spec:  # after resize, as LSS's loader does: [left, top, width, height] in pixels
            where = _parse.join(key, "crop")
            box = _parse.numbers(spec["crop"], length=4, file=file, key=where)
            left, top, w, h = (_parse.integer(v, file=file, key=_parse.join(where, i)) for i, v in enumerate(box))
            try:
                rig = rig.cropped(left, top, w, h)
            except ConfigError as err:
                raise ConfigError(err.message, file=file, key=where) from None
        if spec.get("perturb"):
            deltas = deltas_to_code(spec["perturb"], file=file, key=_parse.join(key, "perturb"))
            rig = rig.perturb(**deltas)
        if "name" in spec:
            rig = rig.renamed(_parse.string(spec["name"], file=file, key=_parse.join(key, "name")))
        return rig
    raise ConfigError(
        f"expected a rig preset name, a rig file path or a mapping, got {type(spec).__name__} {spec!r:.60}",
        file=file,
        key=key,
    )


def _resolve(path: str | os.PathLike, file: str | None) -> Path:
    p = Path(path).expanduser()
    if not p.is_absolute() and file:
        p = Path(file).parent / p
    return p


def _named_or_file(spec: str | os.PathLike, *, file: str | None, key: str | None) -> RigSpec:
    text = os.fspath(spec)
    if isinstance(spec, str) and text in _PRESETS:
        return preset(text)
    path = _resolve(text, file)
    if path.is_file():
        return RigSpec.load(path)
    looks_like_path = os.sep in text or text.endswith((".yaml", ".yml", ".json"))
    if looks_like_path:
        raise ConfigError(f"rig file not found: {path}", file=file, key=key)
    raise ConfigError(
        f"{text!r} is neither a rig preset{_parse.closest(text, PRESET_NAMES)} (known presets: "
        f"{', '.join(PRESET_NAMES)}) nor an existing rig file",
        file=file,
        key=key,
    )
