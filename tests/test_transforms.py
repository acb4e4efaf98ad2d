import math

import numpy as np
import pytest
import torch

from vrkit.geometry import (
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


def test_axis_rotations_are_right_handed():
    # Known answers: a quarter turn about each axis maps the next axis onto the one after it.
    np.testing.assert_allclose(rotation_z(math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rotation_x(math.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(rotation_y(math.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_quaternion_known_values_and_round_trip():
    # nuScenes order (w, x, y, z): 90 degrees about z.
    q = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(quaternion_to_matrix(q), rotation_z(math.pi / 2), atol=1e-12)
    rng = np.random.default_rng(0)
    R = rotation_z(rng.uniform(-3, 3, 50)) @ rotation_y(rng.uniform(-1.5, 1.5, 50)) @ rotation_x(rng.uniform(-3, 3, 50))
    q = matrix_to_quaternion(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)


def test_quaternion_to_matrix_torch_matches_numpy_and_normalises():
    q = np.array([2.0, 0.2, -0.4, 0.6])  # not unit: must be normalised
    R_np = quaternion_to_matrix(q)
    R_t = quaternion_to_matrix(torch.tensor(q))
    np.testing.assert_allclose(R_t.numpy(), R_np, atol=1e-12)
    assert is_rotation(R_np)


def test_transforms_invert_and_apply():
    R = rotation_z(0.3) @ rotation_x(-0.2)
    a_T_b = make_transform(R, np.array([1.0, -2.0, 0.5]))
    p_b = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    p_a = transform_points(a_T_b, p_b)
    np.testing.assert_allclose(p_a[1], [1.0, -2.0, 0.5])
    np.testing.assert_allclose(transform_points(invert_transform(a_T_b), p_a), p_b, atol=1e-12)


def test_torch_transforms_are_differentiable():
    angle = torch.tensor(0.4, dtype=torch.float64, requires_grad=True)
    T = make_transform(rotation_z(angle), torch.zeros(3, dtype=torch.float64))
    p = transform_points(T, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
    p[0, 1].backward()  # y = sin(angle)
    assert angle.grad == pytest.approx(math.cos(0.4))


def test_opencv_to_ego_axes():
    # Camera z (forward) -> ego x; camera x (right) -> ego -y; camera y (down) -> ego -z.
    np.testing.assert_array_equal(OPENCV_TO_EGO @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_array_equal(OPENCV_TO_EGO @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_array_equal(OPENCV_TO_EGO @ [0, 1, 0], [0, 0, -1])
    assert is_rotation(OPENCV_TO_EGO)


def test_is_rotation_rejects_reflections_and_scaling():
    assert not is_rotation(np.diag([1.0, 1.0, -1.0]))
    assert not is_rotation(2 * np.eye(3))
    assert not is_rotation(np.full((3, 3), np.nan))
