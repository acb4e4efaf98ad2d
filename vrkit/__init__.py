"""vrkit: viewpoint robustness for bird's-eye-view segmentation.

The stable public API. Plugins (``plugins/``, or third-party distributions) build on these names
only; the core never imports a plugin by name.

Example:
    >>> import math
    >>> import vrkit
    >>> rig = vrkit.preset("nuscenes_front").perturb(pitch=math.radians(10))
    >>> bool(rig.cameras[0].optical_axis[2] > 0)  # pitch + looks up
    True
"""

from vrkit.data import DEFAULT_CLASSES, BEVGrid, Boxes3D, Frame
from vrkit.errors import (
    ConfigError,
    DataError,
    PluginConflictError,
    PluginError,
    PluginLoadError,
    PluginNotFoundError,
    RigError,
    ShapeError,
    UnsupportedRigError,
    VrkitError,
)
from vrkit.interfaces import BEVModel, DatasetAdapter, ViewSynthesizer
from vrkit.rig import (
    CameraSpec,
    FThetaModel,
    PinholeModel,
    RigSpec,
    SweepPoint,
    expand_sweep,
    load_rig,
    preset,
)

__all__ = [
    "BEVGrid",
    "BEVModel",
    "Boxes3D",
    "CameraSpec",
    "ConfigError",
    "DEFAULT_CLASSES",
    "DataError",
    "DatasetAdapter",
    "FThetaModel",
    "Frame",
    "PinholeModel",
    "PluginConflictError",
    "PluginError",
    "PluginLoadError",
    "PluginNotFoundError",
    "RigError",
    "RigSpec",
    "ShapeError",
    "SweepPoint",
    "UnsupportedRigError",
    "ViewSynthesizer",
    "VrkitError",
    "expand_sweep",
    "load_rig",
    "preset",
]
