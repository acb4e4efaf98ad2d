"""Pinhole and f-theta camera models: known answers, round trips, inversion accuracy, gradients."""

import math

import numpy as np
import pytest
import torch

from vrkit.errors import ConfigError, RigError, ShapeError
from vrkit.rig import FThetaModel, PinholeModel, model_from_dict, project_pinhole, unproject_pinhole

PINHOLE = PinholeModel(fx=800.0, fy=820.0, cx=640.5, cy=360.25)
# A strongly non-linear lens (cubic and quartic terms) so the inversion is really exercised.
FTHETA = FThetaModel(cx=959.5, cy=539.5, bw_poly=(0.0, 1.0e-3, 1.0e-8, 8.0e-11, -1.0e-14), max_fov=math.radians(120))
MODELS = [PINHOLE, FTHETA]


def _points(n, dtype, seed=0, max_angle=math.radians(55)):
    g = torch.Generator().manual_seed(seed)
    theta = torch.rand(n, generator=g, dtype=torch.float64) * max_angle
    phi = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    dist = 1 + 50 * torch.rand(n, generator=g, dtype=torch.float64)
    d = torch.stack([theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()], -1)
    return (d * dist[:, None]).to(dtype)


def test_pinhole_known_projection():
    uv, in_front = PINHOLE.project(torch.tensor([[2.0, -1.0, 10.0], [0.0, 0.0, -5.0]]))
    assert torch.allclose(uv[0], torch.tensor([640.5 + 160.0, 360.25 - 82.0]))
    assert in_front.tolist() == [True, False]
    assert np.array_equal(PINHOLE.matrix, [[800.0, 0, 640.5], [0, 820.0, 360.25], [0, 0, 1]])


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.kind)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_round_trip_batched(model, dtype):
    pts = _points(600, dtype).reshape(3, 4, 50, 3)
    uv, in_front = model.project(pts)
    assert uv.shape == (3, 4, 50, 2) and in_front.shape == (3, 4, 50)
    assert uv.dtype == dtype and in_front.all()
    rays = model.unproject(uv)
    assert rays.dtype == dtype and rays.shape == pts.shape
    expected = pts / pts.norm(dim=-1, keepdim=True)
    tol = 1e-5 if dtype == torch.float32 else 1e-11
    assert torch.allclose(rays, expected, atol=tol)
    assert torch.allclose(rays.norm(dim=-1), torch.ones((), dtype=dtype), atol=tol)


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.kind)
def test_optical_axis_projects_to_principal_point(model):
    uv, in_front = model.project(torch.tensor([0.0, 0.0, 7.0], dtype=torch.float64))
    assert uv.tolist() == pytest.approx([model.cx, model.cy], abs=1e-9)
    assert bool(in_front)
    ray = model.unproject(torch.tensor([model.cx, model.cy], dtype=torch.float64))
    assert ray.tolist() == pytest.approx([0.0, 0.0, 1.0], abs=1e-12)


def test_ftheta_known_angle_maps_to_polynomial_radius():
    # Choose radii, evaluate bw_poly by hand, and check the angle projects back to that radius.
    radii = np.array([1.0, 100.0, 500.0, 900.0])
    thetas = sum(c * radii**k for k, c in enumerate(FTHETA.bw_poly))
    for r, theta, phi in zip(radii, thetas, [0.0, 1.0, 2.5, 4.0]):
        d = torch.tensor([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)], dtype=torch.float64)
        uv, in_front = FTHETA.project(d)
        assert bool(in_front)
        expected = [FTHETA.cx + r * math.cos(phi), FTHETA.cy + r * math.sin(phi)]
        assert uv.tolist() == pytest.approx(expected, abs=1e-6)


def test_ftheta_forward_inversion_accuracy():
    r = torch.linspace(0.0, FTHETA.max_radius, 20001, dtype=torch.float64)
    back = FTHETA.radius(FTHETA.angle(r))
    assert (back - r).abs().max().item() < 1e-6


def test_ftheta_image_v_grows_with_camera_y():
    # OpenCV camera y points down, and so does image v.
    uv, _ = FTHETA.project(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64))
    assert uv[1] > FTHETA.cy and abs(uv[0] - FTHETA.cx) < 1e-9


def test_ftheta_field_of_view_flags_and_stays_finite():
    # 70 degrees off axis is outside a 120-degree lens; a point straight behind too.
    a = math.radians(70)
    pts = torch.tensor([[math.sin(a), 0.0, math.cos(a)], [0.0, 0.0, -1.0], [0.0, 0.1, 1.0]], dtype=torch.float64)
    uv, in_front = FTHETA.project(pts)
    assert in_front.tolist() == [False, False, True]
    assert torch.isfinite(uv).all()
    assert uv[0, 0] > FTHETA.cx + FTHETA.max_radius  # extrapolated past the edge, not folded back


def test_wide_ftheta_sees_behind_the_camera_plane():
    lens = FThetaModel(cx=0.0, cy=0.0, bw_poly=(0.0, 0.01), max_fov=math.radians(200))
    _, in_front = lens.project(torch.tensor([[1.0, 0.0, -0.1], [1.0, 0.0, -1.0]], dtype=torch.float64))
    assert in_front.tolist() == [True, False]  # 95.7 deg is inside 100 deg, 135 deg is not


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.kind)
def test_gradcheck(model):
    pts = _points(4, torch.float64, seed=3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: model.project(p)[0], (pts,))
    uv = model.project(pts.detach())[0].requires_grad_(True)
    assert torch.autograd.gradcheck(model.unproject, (uv,))


def test_gradients_are_finite_on_the_optical_axis():
    for model in MODELS:
        p = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64, requires_grad=True)
        model.project(p)[0].sum().backward()
        assert torch.isfinite(p.grad).all()
        uv = torch.tensor([model.cx, model.cy], dtype=torch.float64, requires_grad=True)
        model.unproject(uv).sum().backward()
        assert torch.isfinite(uv.grad).all()


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.kind)
def test_scaled_and_shifted(model):
    pts = _points(50, torch.float64, seed=5)
    uv = model.project(pts)[0]
    s = 0.25
    uv_s = model.scaled(s, s).project(pts)[0]
    # Pixel centres at integers: resizing by s maps u to s (u + 0.5) - 0.5.
    assert torch.allclose(uv_s, s * (uv + 0.5) - 0.5, atol=1e-7)
    uv_c = model.shifted(100, 40).project(pts)[0]
    assert torch.allclose(uv_c, uv - torch.tensor([100.0, 40.0], dtype=torch.float64), atol=1e-9)


def test_pinhole_non_uniform_scaling_and_ftheta_refusal():
    scaled = PINHOLE.scaled(0.5, 0.25)
    assert (scaled.fx, scaled.fy) == (400.0, 205.0)
    with pytest.raises(RigError, match="non-uniformly"):
        FTHETA.scaled(0.5, 0.25)


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.kind)
def test_dict_round_trip(model):
    back = model_from_dict(model.kind, model.to_dict())
    assert type(back) is type(model)
    for name in ("cx", "cy", "fx", "fy", "bw_poly"):
        assert getattr(back, name, None) == getattr(model, name, None)
    assert math.isclose(getattr(back, "max_fov", 0.0), getattr(model, "max_fov", 0.0), rel_tol=1e-14)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: PinholeModel(0.0, 1.0, 0.0, 0.0), "focal length fx must be positive"),
        (lambda: PinholeModel(1.0, -2.0, 0.0, 0.0), "focal length fy must be positive"),
        (lambda: PinholeModel(1.0, 1.0, float("nan"), 0.0), "cx must be finite"),
        (lambda: FThetaModel(0.0, 0.0, (), 1.0), "at least 2 coefficients"),
        (lambda: FThetaModel(0.0, 0.0, (0.0, 1e-3), 0.0), "max_fov"),
        (lambda: FThetaModel(0.0, 0.0, (0.0, 1e-3), 7.0), "max_fov"),
        (lambda: FThetaModel(0.0, 0.0, (0.0, 1e-3, float("inf")), 2.0), "bw_poly\\[2\\] must be finite"),
        (lambda: FThetaModel(0.0, 0.0, (0.1, 1e-3), 2.0), "bw_poly\\[0\\] must be 0"),
        (lambda: FThetaModel(0.0, 0.0, (0.0, -1e-3), 2.0), "bw_poly\\[1\\] must be positive"),
        # rises to 0.25 rad at r = 500 and falls again: never reaches 60 degrees
        (lambda: FThetaModel(0.0, 0.0, (0.0, 1e-3, -1e-6), math.radians(120)), "never reaches"),
    ],
)
def test_validation(make, message):
    with pytest.raises(RigError, match=message):
        make()


def test_from_dict_errors_name_file_and_key():
    with pytest.raises(RigError, match=r"rig\.yaml: cameras\[0\]\.intrinsics\.fx: focal length must be positive"):
        PinholeModel.from_dict({"fx": -1, "fy": 1, "cx": 0, "cy": 0}, file="rig.yaml", key="cameras[0].intrinsics")
    with pytest.raises(ConfigError, match=r"unknown key 'fxx' \(did you mean 'fx'\?\)"):
        PinholeModel.from_dict({"fxx": 1, "fy": 1, "cx": 0, "cy": 0})
    with pytest.raises(RigError, match="unknown camera model 'fisheye'"):
        model_from_dict("fisheye", {})


def test_bad_shapes():
    with pytest.raises(ShapeError, match=r"\[\.\.\., 3\]"):
        PINHOLE.project(torch.zeros(4, 2))
    with pytest.raises(ShapeError, match="floating-point"):
        FTHETA.unproject(torch.zeros(4, 2, dtype=torch.long))


def test_functional_pinhole_matches_model_and_broadcasts():
    pts = _points(24, torch.float64, seed=7).reshape(2, 3, 4, 3)  # [B, N, P, 3]
    K = torch.stack([torch.as_tensor(PINHOLE.matrix), torch.as_tensor(PINHOLE.scaled(0.5, 0.5).matrix),
                     torch.as_tensor(PINHOLE.shifted(10, 20).matrix)])  # [N, 3, 3]
    uv, depth = project_pinhole(pts, K[None, :, None])
    assert uv.shape == (2, 3, 4, 2) and depth.shape == (2, 3, 4)
    assert torch.allclose(uv[:, 0], PINHOLE.project(pts[:, 0])[0])
    assert torch.allclose(uv[:, 2], PINHOLE.shifted(10, 20).project(pts[:, 2])[0])
    back = unproject_pinhole(uv, K[None, :, None], depth)
    assert torch.allclose(back, pts, atol=1e-10)


def test_unproject_pinhole_with_skew_and_scalar_depth():
    K = torch.tensor([[500.0, 3.0, 300.0], [0.0, 480.0, 200.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    p = torch.tensor([[0.3, -0.7, 4.0]], dtype=torch.float64)
    uv, depth = project_pinhole(p, K)
    assert torch.allclose(unproject_pinhole(uv, K, depth), p)
    assert unproject_pinhole(uv, K, torch.tensor(2.0, dtype=torch.float64))[0, 2].item() == 2.0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.kind)
def test_device_is_preserved(model):
    pts = _points(10, torch.float32).cuda()
    uv, in_front = model.project(pts)
    assert uv.device == pts.device and in_front.device == pts.device
    assert model.unproject(uv).device == pts.device
    assert torch.allclose(model.unproject(uv).cpu(), model.unproject(uv.cpu()), atol=1e-5)
