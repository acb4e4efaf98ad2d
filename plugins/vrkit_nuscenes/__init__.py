"""``nuscenes``: read and write data sets in the nuScenes v1.0 format.

- :class:`NuScenesAdapter` (dataset plugin ``nuscenes``) reads the JSON tables directly, with no
  dependency on nuscenes-devkit: key frames, calibration, ego poses, boxes in the ego frame,
  LIDAR_TOP points as sparse depth per camera, BEV vehicle definitions of LSS and CVT.
- :class:`NuScenesExporter` (exporter plugin ``nuscenes``, ``vrkit export nuscenes SOURCE --out DIR``)
  writes any vrkit frames as a data set the devkit and the code built on it can load.

Example:
    >>> from vrkit_nuscenes import NuScenesAdapter, export_nuscenes
    >>> from vrkit_nuscenes.example import example_frames
    >>> import tempfile, pathlib
    >>> root = export_nuscenes(example_frames(2), pathlib.Path(tempfile.mkdtemp()) / "nusc")
    >>> data = NuScenesAdapter(root, version="v1.0-vrkit")
    >>> data.splits(), len(data.frames("train"))
    (('train', 'val'), 2)
"""

from vrkit_nuscenes.bev import VEHICLE_DEFINITIONS, VehicleDefinition, bev_grid, bev_labels, vehicle_definition
from vrkit_nuscenes.export import NuScenesExporter, export_nuscenes
from vrkit_nuscenes.reader import MINI_SPLITS, NuScenesAdapter
from vrkit_nuscenes.tables import TABLE_NAMES, load_tables, visibility_fraction, visibility_token

__all__ = [
    "NuScenesAdapter",
    "NuScenesExporter",
    "export_nuscenes",
    "VehicleDefinition",
    "VEHICLE_DEFINITIONS",
    "vehicle_definition",
    "bev_grid",
    "bev_labels",
    "MINI_SPLITS",
    "TABLE_NAMES",
    "load_tables",
    "visibility_fraction",
    "visibility_token",
]
