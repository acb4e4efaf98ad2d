"""A rig: named cameras on one vehicle, the perturbation deltas that produced it, and its YAML form."""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
import yaml

from vrkit._yaml import DuplicateKeyError, load_yaml
from vrkit.cache import atomic_write_text
from vrkit.errors import ConfigError, RigError
from vrkit.rig import _parse
from vrkit.rig._parse import ANGLE_DELTAS, DELTA_NAMES
from vrkit.rig.camera import CameraSpec

__all__ = ["RigSpec", "format_deltas", "deltas_to_code", "deltas_to_recipe"]


class _Deltas(dict):
    """A read-only dict (picklable, unlike ``MappingProxyType``) for ``RigSpec.deltas``."""

    def _refuse(self, *args, **kwargs):
        raise TypeError("RigSpec.deltas is read-only; use RigSpec.perturb()")

    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = _refuse  # type: ignore[assignment]

    def __reduce__(self):
        return (_Deltas, (dict(self),))


def _fmt_number(value: float, digits: int) -> str:
    text = f"{value:+.{digits}f}"
    if abs(float(text) - value) > 1e-9:  # more precision than the house style: keep it
        text = f"{value:+.10g}"
    return text.replace("-0.00", "+0.00") if float(text) == 0 else text


def format_deltas(deltas: Mapping[str, float]) -> str:
    """A readable name for deltas given in CODE units, in recipe units: ``pitch-8_height+0.40``.

    Angles are printed in degrees (``+10``, ``-2.5``), distances in metres with two decimals.
    Keys appear in the order ``yaw, pitch, roll, height, depth, lateral``.
    """
    parts = []
    for name in DELTA_NAMES:
        if name in deltas:
            value = float(deltas[name])
            if name in ANGLE_DELTAS:
                deg = round(math.degrees(value), 6) + 0.0  # + 0.0 turns -0.0 into 0.0
                parts.append(f"{name}{deg:+g}")
            else:
                parts.append(f"{name}{_fmt_number(value, 2)}")
    return "_".join(parts)


def deltas_to_code(deltas: Mapping[str, Any], *, file: str | None = None, key: str | None = None) -> dict[str, float]:
    """Recipe-unit deltas (degrees, metres) to code units (radians, metres), validating names and values."""
    deltas = _parse.mapping(deltas, file=file, key=key)
    out: dict[str, float] = {}
    for name, value in deltas.items():
        _parse.delta_name(name, file=file, key=_parse.join(key, str(name)))
        number = _parse.number(value, file=file, key=_parse.join(key, name))
        out[name] = math.radians(number) if name in ANGLE_DELTAS else number
    return out


def deltas_to_recipe(deltas: Mapping[str, float]) -> dict[str, float]:
    """Code-unit deltas (radians, metres) to recipe units (degrees, metres)."""
    # Degrees rounded to 10 decimals (5e-11 deg < 1e-12 rad, the equality tolerance of RigSpec).
    return {k: round(math.degrees(v), 10) + 0.0 if k in ANGLE_DELTAS else float(v) for k, v in deltas.items()}


@dataclass(frozen=True, eq=False)
class RigSpec:
    """A camera rig: a name, one or more uniquely named cameras, and the deltas applied so far.

    Args:
        name: e.g. ``"nuscenes_front"`` or, after :meth:`perturb`, ``"nuscenes_front@pitch+10"``.
        cameras: the cameras, in the order images are stacked (``Frame.images[k]`` is camera k).
        deltas: accumulated viewpoint deltas in code units (radians, metres), keys among
            ``yaw, pitch, roll, height, depth, lateral``; ``{}`` for an unperturbed rig.

    Equality is by value (cameras and deltas to 1e-12, as files store degrees); equal rigs hash equal.

    Example:
        >>> from vrkit.rig import preset
        >>> rig = preset("nuscenes_front").perturb(pitch=math.radians(10))
        >>> rig.name, round(float(rig.cameras[0].optical_axis[2]), 4)
        ('nuscenes_front@pitch+10', 0.1736)
    """

    name: str
    cameras: tuple[CameraSpec, ...]
    deltas: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise RigError(f"rig name must be a non-empty string, got {self.name!r}")
        cameras = tuple(self.cameras) if not isinstance(self.cameras, CameraSpec) else (self.cameras,)
        if not cameras:
            raise RigError(f"rig {self.name}: needs at least one camera")
        for cam in cameras:
            if not isinstance(cam, CameraSpec):
                raise RigError(f"rig {self.name}: cameras must be CameraSpec, got {type(cam).__name__}")
        names = [c.name for c in cameras]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise RigError(f"rig {self.name}: camera names must be unique, repeated: {', '.join(duplicates)}")
        deltas = {}
        for key, value in dict(self.deltas).items():
            if key not in DELTA_NAMES:
                raise RigError(f"rig {self.name}: unknown delta {key!r}{_parse.closest(key, DELTA_NAMES)}")
            if not math.isfinite(float(value)):
                raise RigError(f"rig {self.name}: delta {key} must be finite, got {value}")
            deltas[key] = float(value)
        object.__setattr__(self, "cameras", cameras)
        object.__setattr__(self, "deltas", _Deltas({k: deltas[k] for k in DELTA_NAMES if k in deltas}))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RigSpec):
            return NotImplemented
        return (
            self.name == other.name
            and self.cameras == other.cameras
            and self.deltas.keys() == other.deltas.keys()
            and all(math.isclose(v, other.deltas[k], rel_tol=1e-12, abs_tol=1e-12) for k, v in self.deltas.items())
        )

    def __hash__(self) -> int:
        return hash((self.name, self.cameras))

    def __repr__(self) -> str:
        return f"RigSpec(name={self.name!r}, cameras={list(self.camera_names)}, deltas={dict(self.deltas)})"

    # -- cameras --------------------------------------------------------------------------------

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def camera(self, name: str) -> CameraSpec:
        """The camera called ``name``; unknown names raise ConfigError listing the rig's cameras."""
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise ConfigError(
            f"rig {self.name} has no camera {name!r}{_parse.closest(name, self.camera_names)}; "
            f"cameras: {', '.join(self.camera_names)}"
        )

    def intrinsics_tensor(self, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
        """``[N, 3, 3]`` pinhole intrinsics (RigError for f-theta cameras: rectify first)."""
        return torch.as_tensor(np.stack([c.intrinsics for c in self.cameras]), dtype=dtype, device=device)

    def extrinsics_tensor(self, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
        """``[N, 4, 4]`` ``sensor_to_ego`` transforms."""
        return torch.as_tensor(np.stack([c.sensor_to_ego for c in self.cameras]), dtype=dtype, device=device)

    # -- derived rigs ---------------------------------------------------------------------------

    @property
    def base_name(self) -> str:
        """The name without the ``@deltas`` suffix that :meth:`perturb` adds."""
        return self.name.split("@", 1)[0]

    def renamed(self, name: str) -> "RigSpec":
        return RigSpec(name, self.cameras, self.deltas)

    def perturb(
        self,
        yaw: float = 0.0,
        pitch: float = 0.0,
        roll: float = 0.0,
        height: float = 0.0,
        depth: float = 0.0,
        lateral: float = 0.0,
        name: str | None = None,
    ) -> "RigSpec":
        """Every camera moved by the same deltas (radians, metres) about its own optical centre.

        Signs and composition are those of :func:`vrkit.rig.camera.perturb_pose`. ``deltas``
        accumulate (deltas that sum to zero are dropped); the default name is the base name plus
        the accumulated deltas in degrees and metres, e.g. ``nuscenes_front@pitch+10_height+0.20``.
        """
        step = {"yaw": yaw, "pitch": pitch, "roll": roll, "height": height, "depth": depth, "lateral": lateral}
        for key, value in step.items():
            if not math.isfinite(float(value)):
                raise RigError(f"rig {self.name}: perturbation {key} must be finite, got {value}")
        pitch_total = self.deltas.get("pitch", 0.0) + float(pitch)
        if abs(pitch_total) > math.pi / 2:  # a camera tipped over is not a rig change
            raise RigError(f"rig {self.name}: pitch change of {math.degrees(pitch_total):+.1f} deg is beyond ±90 deg")
        cameras = tuple(c.perturbed(**step) for c in self.cameras)
        for before, after in zip(self.cameras, cameras):
            if before.position[2] >= 0 > after.position[2]:
                raise RigError(f"rig {self.name}: height change {float(step['height']):+g} m puts camera {after.name} "
                               f"below the ground (z = {after.position[2]:.2f} m in the ego frame)")
        total = {k: self.deltas.get(k, 0.0) + float(step[k]) for k in DELTA_NAMES}
        total = {k: v for k, v in total.items() if v != 0.0}
        if name is None:
            name = f"{self.base_name}@{format_deltas(total)}" if total else self.base_name
        return RigSpec(name, cameras, total)

    def resized(self, width: int, height: int) -> "RigSpec":
        """All cameras resized to ``width x height`` (the name is kept: the viewpoint is the same)."""
        return RigSpec(self.name, tuple(c.resized(width, height) for c in self.cameras), self.deltas)

    def cropped(self, left: int, top: int, width: int, height: int) -> "RigSpec":
        """All cameras seeing the ``width x height`` window at ``(left, top)`` of their images (name kept).

        Raises:
            RigError: the window does not lie inside a camera's image.
        """
        for c in self.cameras:
            if left < 0 or top < 0 or width <= 0 or height <= 0 or left + width > c.width or top + height > c.height:
                raise RigError(f"camera {c.name}: crop [{left}, {top}, {width}, {height}] (left, top, width, height) "
                               f"does not fit in its {c.width}x{c.height} image")
        return RigSpec(self.name, tuple(c.cropped(left, top, width, height) for c in self.cameras), self.deltas)

    # -- files ----------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The rig-file form (recipe units: degrees for angles, quaternions w, x, y, z)."""
        out: dict[str, Any] = {"name": self.name, "cameras": [c.to_dict() for c in self.cameras]}
        if self.deltas:
            out["deltas"] = deltas_to_recipe(self.deltas)
        return out

    @classmethod
    def from_dict(cls, data: Mapping, *, file: str | None = None, key: str | None = None) -> "RigSpec":
        data = _parse.mapping(data, file=file, key=key, what="a rig mapping with name and cameras")
        _parse.check_keys(data, allowed=("name", "cameras", "deltas"), required=("name", "cameras"), file=file, key=key)
        name = _parse.string(data["name"], file=file, key=_parse.join(key, "name"))
        cams_key = _parse.join(key, "cameras")
        items = data["cameras"]
        if not isinstance(items, list) or not items:
            raise RigError("expected a non-empty list of cameras", file=file, key=cams_key)
        cameras = tuple(CameraSpec.from_dict(c, file=file, key=_parse.join(cams_key, i)) for i, c in enumerate(items))
        deltas = deltas_to_code(data.get("deltas") or {}, file=file, key=_parse.join(key, "deltas"))
        try:
            return cls(name, cameras, deltas)
        except RigError as err:
            raise RigError(err.message, file=file, key=key) from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> "RigSpec":
        """Read a rig YAML file (``yaml.safe_load``; a key given twice in one mapping is refused)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as err:
            raise ConfigError(f"not a UTF-8 text file (byte {err.start} is {err.object[err.start:err.start + 1]!r}); "
                              "rig files are UTF-8 YAML", file=str(path)) from None
        except OSError as err:
            raise ConfigError(f"cannot read rig file: {err.strerror or err}", file=str(path)) from None
        try:
            data = load_yaml(text)
        except DuplicateKeyError as err:
            raise ConfigError(err.reason, file=str(path), key=functools.reduce(_parse.join, err.path, None)) from None
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            raise ConfigError(f"invalid YAML{where}: {getattr(err, 'problem', None) or err}", file=str(path)) from None
        return cls.from_dict(data, file=str(path))

    def save(self, path: str | os.PathLike) -> Path:
        """Write the rig as YAML, atomically (temporary file, then ``os.replace``)."""
        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)
        return atomic_write_text(path, text)
