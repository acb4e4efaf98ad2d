"""Cameras and rigs: projection models, camera poses, rig files and presets, sweeps, rectification.

Convention:
    Ego frame x forward, y left, z up; camera frame OpenCV (x right, y down, z forward);
    ``sensor_to_ego`` 4x4 extrinsics; pixel ``(col, row)`` centred at ``uv = (col, row)``.
    Radians and metres in code, degrees in files, recipes and on the CLI.
"""

from vrkit.rig.models import (
    CameraModel,
    FThetaModel,
    PinholeModel,
    model_from_dict,
    project_pinhole,
    unproject_pinhole,
)
from vrkit.rig.camera import CameraSpec, perturb_pose, yaw_pitch_roll
from vrkit.rig.rig import RigSpec, deltas_to_code, deltas_to_recipe, format_deltas
from vrkit.rig.presets import PRESET_NAMES, level_pose, load_rig, preset
from vrkit.rig.sweeps import SweepPoint, apply_sweep, expand_sweep, sweep_values
from vrkit.rig.rectify import OUTSIDE, rectification_maps, rectify
from vrkit.rig._parse import DELTA_NAMES

__all__ = [
    "CameraModel",
    "PinholeModel",
    "FThetaModel",
    "model_from_dict",
    "project_pinhole",
    "unproject_pinhole",
    "CameraSpec",
    "perturb_pose",
    "yaw_pitch_roll",
    "RigSpec",
    "deltas_to_code",
    "deltas_to_recipe",
    "format_deltas",
    "PRESET_NAMES",
    "preset",
    "load_rig",
    "level_pose",
    "SweepPoint",
    "expand_sweep",
    "apply_sweep",
    "sweep_values",
    "DELTA_NAMES",
    "OUTSIDE",
    "rectification_maps",
    "rectify",
]
