"""Data types shared by every layer: frames, 3D boxes, the BEV grid and label definitions."""

from vrkit.data.bev import DEFAULT_CLASSES, BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.data.labels import LabelDefinition
from vrkit.data.sequence import LazyFrames

__all__ = ["BEVGrid", "Boxes3D", "DEFAULT_CLASSES", "Frame", "LabelDefinition", "LazyFrames"]
