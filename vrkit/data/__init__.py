"""Data types shared by every layer: frames, 3D boxes and the BEV grid."""

from vrkit.data.bev import DEFAULT_CLASSES, BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.data.sequence import LazyFrames

__all__ = ["BEVGrid", "Boxes3D", "DEFAULT_CLASSES", "Frame", "LazyFrames"]
