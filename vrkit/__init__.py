"""vrkit: viewpoint robustness for bird's-eye-view segmentation.

The stable public API. Plugins (``plugins/``, or third-party distributions) build on these names
only; the core never imports a plugin by name. Names are imported on first access, so that
``vrkit plugins`` and ``vrkit run --plan`` do not pay for torch before they need it.

Example:
    >>> import math
    >>> import vrkit
    >>> rig = vrkit.preset("nuscenes_front").perturb(pitch=math.radians(10))
    >>> bool(rig.cameras[0].optical_axis[2] > 0)  # pitch + looks up
    True
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS: dict[str, str] = {
    # data types
    "BEVGrid": "vrkit.data",
    "Boxes3D": "vrkit.data",
    "DEFAULT_CLASSES": "vrkit.data",
    "Frame": "vrkit.data",
    "LazyFrames": "vrkit.data",
    # rigs and cameras
    "CameraSpec": "vrkit.rig",
    "FThetaModel": "vrkit.rig",
    "PinholeModel": "vrkit.rig",
    "RigSpec": "vrkit.rig",
    "SweepPoint": "vrkit.rig",
    "expand_sweep": "vrkit.rig",
    "load_rig": "vrkit.rig",
    "preset": "vrkit.rig",
    # plugin interfaces and registry
    "BEVModel": "vrkit.interfaces",
    "DatasetAdapter": "vrkit.interfaces",
    "Exporter": "vrkit.interfaces",
    "ViewSynthesizer": "vrkit.interfaces",
    "Registry": "vrkit.registry",
    "default_registry": "vrkit.registry",
    "get_plugin": "vrkit.registry",
    "create_plugin": "vrkit.registry",
    # recipes
    "load_recipe": "vrkit.recipes",
    "build_plan": "vrkit.recipes",
    # errors
    "VrkitError": "vrkit.errors",
    "ConfigError": "vrkit.errors",
    "RigError": "vrkit.errors",
    "ShapeError": "vrkit.errors",
    "DataError": "vrkit.errors",
    "UnsupportedRigError": "vrkit.errors",
    "PluginError": "vrkit.errors",
    "PluginNotFoundError": "vrkit.errors",
    "PluginLoadError": "vrkit.errors",
    "PluginConflictError": "vrkit.errors",
    "PluginFailure": "vrkit.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'vrkit' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this hook
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:  # static analysers and IDEs see the eager imports
    from vrkit.data import DEFAULT_CLASSES, BEVGrid, Boxes3D, Frame, LazyFrames
    from vrkit.errors import (
        ConfigError,
        DataError,
        PluginConflictError,
        PluginError,
        PluginFailure,
        PluginLoadError,
        PluginNotFoundError,
        RigError,
        ShapeError,
        UnsupportedRigError,
        VrkitError,
    )
    from vrkit.interfaces import BEVModel, DatasetAdapter, Exporter, ViewSynthesizer
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.registry import Registry, create_plugin, default_registry, get_plugin
    from vrkit.rig import CameraSpec, FThetaModel, PinholeModel, RigSpec, SweepPoint, expand_sweep, load_rig, preset
