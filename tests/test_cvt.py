"""CVT plugin: conformance, camera counts, ray geometry and cross-camera attention."""

import math

import numpy as np
import pytest
import torch

from vrkit.data import BEVGrid
from vrkit.errors import ConfigError
from vrkit.geometry.transforms import OPENCV_TO_EGO, make_transform, rotation_z
from vrkit.rig import preset
from vrkit.testing import parametrize_with_checks
from vrkit_cvt import CVTModel, pixel_rays

GRID = BEVGrid(x=(0.0, 24.0), y=(-12.0, 12.0), resolution=1.0)


@parametrize_with_checks([CVTModel])
def test_vrkit_conformance(plugin, check):
    check(plugin)


@pytest.mark.parametrize("rig_name", ["nuscenes_front", "nuscenes_6cam"])
def test_one_and_six_cameras(rig_name):
    rig = preset(rig_name).resized(64, 32)
    model = CVTModel(grid=GRID, **CVTModel.example_options()).eval()
    n = len(rig.cameras)
    K, E = rig.intrinsics_tensor()[None], rig.extrinsics_tensor()[None]
    with torch.no_grad():
        out = model(torch.rand(1, n, 3, 32, 64), K, E)
    assert out.shape == (1, *GRID.shape)
    assert torch.isfinite(out).all()


def test_pixel_rays_point_along_the_optical_axis_at_the_principal_point():
    # Stride 8 on a 64x32 image: cell (1, 3) stands for pixel (27.5, 11.5) = the principal point.
    K = torch.tensor([[40.0, 0.0, 27.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    yaw = math.radians(30.0)
    E = torch.from_numpy(make_transform(rotation_z(yaw) @ OPENCV_TO_EGO, np.array([1.0, 0.0, 1.5])))
    rays = pixel_rays(K[None, None], E[None, None], (4, 8), 8)
    assert rays.shape == (1, 1, 32, 3)
    torch.testing.assert_close(rays[0, 0, 1 * 8 + 3], torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=torch.float64))
    # One cell to the right (8 px) turns the ray right (ego -y) by atan(8 / 40).
    right = rays[0, 0, 1 * 8 + 4]
    assert math.atan2(-float(right[1]), float(right[0])) == pytest.approx(math.atan(8 / 40) - yaw, abs=1e-9)


def test_every_camera_can_change_the_prediction():
    """Attention spans all cameras: altering only the last camera's image changes the logits."""
    rig = preset("nuscenes_6cam").resized(64, 32)
    torch.manual_seed(0)
    model = CVTModel(grid=GRID, **CVTModel.example_options()).eval()
    K, E = rig.intrinsics_tensor()[None], rig.extrinsics_tensor()[None]
    images = torch.rand(1, 6, 3, 32, 64)
    other = images.clone()
    other[:, 5] = torch.rand(3, 32, 64)
    with torch.no_grad():
        a, b = model(images, K, E), model(other, K, E)
    assert (a - b).abs().max() > 1e-5


def test_grid_must_divide_by_the_decoder_upsampling():
    with pytest.raises(ConfigError, match="divisible"):
        CVTModel(grid=BEVGrid(x=(0.0, 10.0), y=(-5.0, 5.0), resolution=1.0), upsamples=2)
    with pytest.raises(ConfigError, match="scale"):
        CVTModel(grid=GRID, scales=(8, 12))
