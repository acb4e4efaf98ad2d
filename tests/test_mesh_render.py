"""The differentiable lattice-mesh renderer against known answers."""

import math

import pytest
import torch
import torch.nn.functional as F

from vrkit.geometry.transforms import rotation_y
from vrkit.render.mesh import (
    bounded_offsets,
    inverse_depth,
    lattice_faces,
    lattice_mesh,
    lattice_pixels,
    rasterize,
    render_mesh,
)
from vrkit.rig.models import FThetaModel, PinholeModel

H, W = 24, 40
CAM = PinholeModel(30.0, 28.0, 19.5, 11.5)


def texture(b=1, dtype=torch.float32):
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    img = torch.stack([0.5 + 0.4 * torch.sin(u * 0.4), 0.5 + 0.4 * torch.cos(v * 0.5), 0.5 + 0.3 * torch.sin((u + v) * 0.2)])
    return img[None].repeat(b, 1, 1, 1)


def pose(R=None, t=(0.0, 0.0, 0.0), dtype=torch.float32):
    T = torch.eye(4, dtype=dtype)
    if R is not None:
        T[:3, :3] = torch.as_tensor(R, dtype=dtype)
    T[:3, 3] = torch.as_tensor(t, dtype=dtype)
    return T[None]


def test_identity_camera_returns_the_input_for_any_depths():
    torch.manual_seed(0)
    depth = 3.0 + 20.0 * torch.rand(1, 5, 9)
    offsets = bounded_offsets(torch.randn(1, 5, 9, 2) * 3, W, H)
    verts, faces = lattice_mesh(CAM, depth, offsets, W, H)
    tex = texture()
    out = render_mesh(verts, faces, tex, CAM, CAM, pose(), (H, W))
    assert out.mask.all()
    torch.testing.assert_close(out.image, tex, atol=1e-4, rtol=0)
    assert (out.depth > 2.9).all() and (out.depth < 23.1).all()


def test_fronto_parallel_plane_renders_as_the_plane_homography():
    d = 8.0
    verts, faces = lattice_mesh(CAM, torch.full((1, 4, 6), d), None, W, H)
    R = torch.as_tensor(rotation_y(math.radians(4.0)), dtype=torch.float32)
    t = torch.tensor([0.6, -0.3, 0.5])
    out = render_mesh(verts, faces, texture(), CAM, CAM, pose(R, t), (H, W))
    # Plane n.X = d in the source: X_t = (R + t n^T / d) X_s, so p_t ~ K (R + t n^T / d) K^-1 p_s.
    K = torch.as_tensor(CAM.matrix, dtype=torch.float32)
    n = torch.tensor([0.0, 0.0, 1.0])
    Hm = K @ (R + t[:, None] * n[None] / d) @ torch.linalg.inv(K)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    q = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(Hm).T
    src = q[..., :2] / q[..., 2:]
    grid = torch.stack([(src[..., 0] + 0.5) / W * 2 - 1, (src[..., 1] + 0.5) / H * 2 - 1], -1)[None]
    expected = F.grid_sample(texture(), grid, mode="bilinear", padding_mode="border", align_corners=False)
    inside = (src[..., 0] >= -0.5) & (src[..., 0] <= W - 0.5) & (src[..., 1] >= -0.5) & (src[..., 1] <= H - 0.5)
    m = out.mask[0, 0]
    assert m.float().mean() > 0.6
    assert (m == inside).float().mean() > 0.97  # only edge pixels may differ
    torch.testing.assert_close(out.image[0][:, m], expected[0][:, m], atol=1e-4, rtol=0)
    # Depth in the target: z of the plane point, (R X_s + t)_z with X_s = d K^-1 p_s.
    X_s = d * torch.cat([src, torch.ones_like(src[..., :1])], -1) @ torch.linalg.inv(K).T
    z_t = (X_s @ R.T + t)[..., 2]
    torch.testing.assert_close(out.depth[0, 0][m], z_t[m], atol=1e-3, rtol=1e-4)


def test_nearest_triangle_wins_the_depth_test():
    # Two triangles covering the same pixels: the far one listed first.
    screen = torch.tensor([[[0.0, 0.0], [9.0, 0.0], [0.0, 9.0], [0.0, 0.0], [9.0, 0.0], [0.0, 9.0]]])
    depth = torch.tensor([[10.0, 10.0, 10.0, 4.0, 4.0, 4.0]])
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]])
    face = rasterize(screen, depth, faces, (10, 10))
    assert (face[0, 1, 1] == 1) and (face[0, 8, 8] == -1)
    keep = torch.tensor([[True, False]])
    assert rasterize(screen, depth, faces, (10, 10), keep)[0, 1, 1] == 0
    # Behind the camera: not drawn.
    assert (rasterize(screen, -depth, faces, (10, 10)) == -1).all()


def test_gradients_match_finite_differences():
    torch.manual_seed(1)
    cam = PinholeModel(9.0, 9.0, 5.5, 4.5)
    depth = (4.0 + torch.rand(1, 3, 4, dtype=torch.float64)).requires_grad_()
    raw = (0.3 * torch.randn(1, 3, 4, 2, dtype=torch.float64)).requires_grad_()
    tex = torch.rand(1, 3, 10, 12, dtype=torch.float64)
    T = pose(torch.as_tensor(rotation_y(0.03)), (0.2, 0.1, -0.1), dtype=torch.float64)
    weights = torch.rand(1, 4, 10, 12, dtype=torch.float64)

    def f(depth, raw):
        verts, faces = lattice_mesh(cam, depth, bounded_offsets(raw, 12, 10), 12, 10)
        out = render_mesh(verts, faces, tex, cam, cam, T, (10, 12))
        return (torch.cat([out.image, out.depth], 1) * weights).sum()

    assert torch.autograd.gradcheck(f, (depth, raw), eps=1e-6, atol=1e-5)
    f(depth, raw).backward()
    assert depth.grad.abs().sum() > 0 and raw.grad.abs().sum() > 0


def test_fisheye_identity_and_batched_models():
    fish = FThetaModel(cx=19.5, cy=11.5, bw_poly=(0.0, 0.045), max_fov=math.radians(120))
    verts, faces = lattice_mesh([fish, CAM], torch.full((2, 5, 9), 6.0), None, W, H)
    tex = texture(2)
    out = render_mesh(verts, faces, tex, [fish, CAM], [fish, CAM], pose().repeat(2, 1, 1), (H, W))
    torch.testing.assert_close(out.image[out.mask.expand_as(tex)], tex[out.mask.expand_as(tex)], atol=1e-4, rtol=0)
    assert out.mask[1].all() and out.mask[0].float().mean() > 0.9
    # Item 1 rendered alone gives the same as in the batch.
    alone = render_mesh(verts[1:], faces, tex[1:], CAM, CAM, pose(), (H, W))
    torch.testing.assert_close(alone.image, out.image[1:])


def test_parameterisations_are_bounded():
    raw = torch.randn(2, 4, 7, 2) * 100
    off = bounded_offsets(raw, 60, 30)
    assert (off[..., 0].abs() <= 5.0).all() and (off[..., 1].abs() <= 5.0).all()  # half of a 10 x 10 cell
    assert (off[:, :, 0, 0] == 0).all() and (off[:, 0, :, 1] == 0).all() and (off[:, -1, :, 1] == 0).all()
    z = inverse_depth(torch.linspace(-30, 30, 101, dtype=torch.float64), 1.0, 100.0)
    assert z.min() >= 1.0 and z.max() <= 100.0 and (z.diff() <= 0).all() and z[0] > 99 and z[-1] < 1.01
    assert lattice_faces(3, 4).shape == (12, 3)
    pix = lattice_pixels(3, 5, 40, 20)
    assert pix[0, 0].tolist() == [-0.5, -0.5] and pix[-1, -1].tolist() == [39.5, 19.5]


def test_device_and_dtype_follow_the_inputs():
    verts, faces = lattice_mesh(CAM, torch.full((1, 3, 3), 5.0, dtype=torch.float64), None, W, H)
    out = render_mesh(verts, faces, texture(dtype=torch.float64), CAM, CAM, pose(dtype=torch.float64), (H, W))
    assert out.image.dtype == torch.float64 and out.depth.dtype == torch.float64
    assert out.face.dtype == torch.int64 and out.mask.dtype == torch.bool
