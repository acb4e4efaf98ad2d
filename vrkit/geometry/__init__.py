"""Pure geometry: rigid transforms and rotations (``transforms``), camera models (``cameras``)."""

from vrkit.geometry.transforms import (
    OPENCV_TO_EGO,
    invert_transform,
    is_rotation,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    rotation_x,
    rotation_y,
    rotation_z,
    transform_points,
)

__all__ = [
    "OPENCV_TO_EGO",
    "invert_transform",
    "is_rotation",
    "make_transform",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "rotation_x",
    "rotation_y",
    "rotation_z",
    "transform_points",
]
