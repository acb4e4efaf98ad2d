"""Rectification maps and resampling, checked against cv2.remap and kornia's remap."""

import math

import cv2
import numpy as np
import pytest
import torch
from kornia.geometry.transform import remap

from vrkit.errors import RigError, ShapeError
from vrkit.rig import OUTSIDE, CameraSpec, PinholeModel, level_pose, preset, rectification_maps, rectify


def small_ftheta():
    return preset("drivesim_ftheta_front").cameras[0].resized(192, 108)


def smooth_image(h, w, channels=3, seed=0):
    """Low-frequency content, so cv2's 1/32-pixel weights barely matter."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    phases = torch.rand(channels, 2, generator=g) * 6
    img = torch.stack([0.5 + 0.25 * torch.sin(7 * xx + p[0]) * torch.cos(5 * yy + p[1]) for p in phases])
    return img.float()


def test_pinhole_source_same_fov_gives_identity_maps():
    W, H, fov = 64, 48, 50.0
    f = (W / 2) / math.tan(math.radians(fov) / 2)
    src = CameraSpec("cam", W, H, PinholeModel(f, f, W / 2, H / 2), level_pose(1.0, 0.0, 1.5))
    target, mx, my = rectification_maps(src, fov)
    assert target == src
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    assert mx.dtype == np.float32 and mx.shape == (H, W)
    assert np.abs(mx - cols).max() < 1e-4 and np.abs(my - rows).max() < 1e-4
    img = smooth_image(H, W)
    out, valid = rectify(img, mx, my)
    assert torch.allclose(out, img, atol=1e-4) and valid.all()


def test_target_camera_parameters():
    target, mx, my = rectification_maps(small_ftheta(), 50.0, width=160, height=90)
    m = target.model
    assert isinstance(m, PinholeModel) and (target.width, target.height) == (160, 90)
    assert (m.cx, m.cy) == (80.0, 45.0)
    assert m.fx == m.fy == pytest.approx(80.0 / math.tan(math.radians(25.0)))
    assert np.array_equal(target.sensor_to_ego, small_ftheta().sensor_to_ego)
    assert mx.shape == my.shape == (90, 160)


def test_maps_agree_with_rays_through_the_ego_frame():
    src = small_ftheta().perturbed(yaw=0.3, pitch=-0.1)  # a non-trivial pose
    target, mx, my = rectification_maps(src, 50.0, 160, 90)
    # The principal point of the target looks along the optical axis: the source's principal point.
    assert mx[45, 80] == pytest.approx(src.model.cx, abs=1e-3) and my[45, 80] == pytest.approx(src.model.cy, abs=1e-3)
    pix = torch.tensor([[0.0, 0.0], [159.0, 89.0], [37.0, 61.0], [120.0, 10.0]], dtype=torch.float64)
    origins, dirs = target.rays_ego(pix)
    uv, _, visible = src.project_ego(origins + 25.0 * dirs)
    assert visible.all()
    for (c, r), (u, v) in zip(pix.long().tolist(), uv.tolist()):
        assert mx[r, c] == pytest.approx(u, abs=1e-3) and my[r, c] == pytest.approx(v, abs=1e-3)
    # A 50-degree pinhole corner is ~29 degrees off axis, so it lands well inside the f-theta image.
    assert 0 < mx.min() and mx.max() < src.width - 1 and 0 < my.min() and my.max() < src.height - 1


def test_cv2_kornia_and_rectify_agree_on_ftheta_source():
    src = small_ftheta()
    _, mx, my = rectification_maps(src, 50.0, 160, 90)
    img = smooth_image(src.height, src.width)
    ref_cv2 = cv2.remap(img.permute(1, 2, 0).numpy(), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ref_kornia = remap(img[None], torch.from_numpy(mx)[None], torch.from_numpy(my)[None], mode="bilinear",
                       padding_mode="zeros", align_corners=True, normalized_coordinates=False)[0]
    ours, valid = rectify(img, mx, my)
    assert valid.shape == (1, 90, 160) and valid.all()
    assert torch.allclose(ours, ref_kornia, atol=1e-5)
    assert np.abs(ref_cv2 - ref_kornia.permute(1, 2, 0).numpy()).max() < 5e-3


def test_rectify_batched_differentiable_and_preserves_dtype():
    src = small_ftheta()
    _, mx, my = rectification_maps(src, 50.0, 32, 18)
    imgs = smooth_image(src.height, src.width).double().expand(2, 3, 3, -1, -1).clone().requires_grad_(True)
    out, valid = rectify(imgs, torch.from_numpy(mx), torch.from_numpy(my))
    assert out.shape == (2, 3, 3, 18, 32) and out.dtype == torch.float64 and valid.shape == (2, 3, 1, 18, 32)
    out.sum().backward()
    assert imgs.grad.abs().sum() > 0


def test_views_outside_the_source_are_marked():
    src = small_ftheta()
    # A 150-degree pinhole sees past the 120-degree lens: its corners map OUTSIDE and are invalid.
    _, mx, my = rectification_maps(src, 150.0, 64, 36)
    assert mx[0, 0] == OUTSIDE and my[0, 0] == OUTSIDE
    out, valid = rectify(torch.ones(3, src.height, src.width), mx, my)
    assert not valid[0, 0, 0] and valid[0, 18, 32]
    assert out[:, 0, 0].abs().max() == 0
    assert cv2.remap(np.ones((src.height, src.width), np.float32), mx, my, cv2.INTER_LINEAR)[0, 0] == 0


def test_errors():
    with pytest.raises(RigError, match=r"\(0, 180\)"):
        rectification_maps(small_ftheta(), 180.0)
    with pytest.raises(ShapeError, match=r"\[H, W\]"):
        rectify(torch.zeros(3, 8, 8), np.zeros((4, 4)), np.zeros((4, 5)))
