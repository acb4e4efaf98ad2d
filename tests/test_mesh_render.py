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


# -- the rasterizer against a brute-force reference -------------------------------------------------


def reference_faces(screen, depth, faces, size, keep=None, margin=1e-4):
    """Every (pixel, triangle) pair in float64: ``(strict [B, P, F], loose [B, P, F], z [B, P, F])``.

    ``strict``: the pixel centre is inside by a margin; ``loose``: inside or within the margin of an
    edge (where the rasterizer may go either way); ``z``: the triangle's depth there (1/z interpolated).
    """
    H, W = size
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    p = torch.stack([u.reshape(-1), v.reshape(-1)], -1)[None, :, None]  # [1, P, 1, 2]
    s = screen.double()[:, faces][:, None]  # [B, 1, F, 3, 2]
    zf = depth.double()[:, faces][:, None]  # [B, 1, F, 3]
    a, b, c = s[..., 0, :], s[..., 1, :], s[..., 2, :]

    def cross(o, q, r):
        return (q[..., 0] - o[..., 0]) * (r[..., 1] - o[..., 1]) - (q[..., 1] - o[..., 1]) * (r[..., 0] - o[..., 0])

    area = cross(a, b, c)
    lam = torch.stack([cross(p, b, c), cross(a, p, c), cross(a, b, p)], -1) / area[..., None]
    valid = (zf > 0).all(-1) & (area.abs() > 1e-9)
    if keep is not None:
        valid = valid & keep[:, None]
    strict = valid & (lam > margin).all(-1)
    loose = valid & (lam > -margin).all(-1)
    z = 1.0 / (lam / zf).sum(-1)
    return strict, loose, z


def check_against_reference(screen, depth, faces, size, keep=None):
    face = rasterize(screen, depth, faces, size, keep).reshape(screen.shape[0], -1)
    strict, loose, z = reference_faces(screen, depth, faces, size, keep)
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    nearest = torch.where(strict, z, inf).amin(-1)  # [B, P] nearest strictly covering triangle
    got = face.clamp_min(0)
    got_loose = loose.gather(-1, got[..., None])[..., 0]
    got_z = z.gather(-1, got[..., None])[..., 0]
    drawn = face >= 0
    # A pixel strictly inside some triangle is drawn; one in no triangle (even loosely) is not.
    assert (drawn | ~strict.any(-1)).all()
    assert (~drawn | loose.any(-1)).all()
    # What is drawn covers the pixel and is the nearest (up to ties within float32 precision).
    assert got_loose[drawn].all()
    assert (got_z <= nearest * (1 + 1e-4))[drawn].all()
    # Away from edges and ties the answer is unique: it must be exactly the reference's.
    clear = (strict == loose).all(-1)
    z_strict = torch.where(strict, z, inf)
    two = torch.cat([z_strict, inf.expand(*z_strict.shape[:-1], 1)], -1).topk(2, -1, largest=False).values
    unique = clear & (two[..., 1] > two[..., 0] * (1 + 1e-3))
    expected = torch.where(strict.any(-1), z_strict.argmin(-1), torch.full_like(face, -1))
    decided = unique | (clear & ~strict.any(-1))
    assert (face == expected)[decided].all()
    return face, decided


def test_rasterizer_matches_brute_force_on_random_triangle_soups():
    gen = torch.Generator().manual_seed(3)
    for trial in range(6):
        B, n_tri, H, W = 2, 12, 14, 19
        screen = torch.rand(B, 3 * n_tri, 2, generator=gen) * torch.tensor([W * 1.3, H * 1.3]) - torch.tensor([W * 0.15, H * 0.15])
        if trial % 2:
            screen = screen.round()  # integer vertices: edges and corners through pixel centres
        depth = 1.0 + 20.0 * torch.rand(B, 3 * n_tri, generator=gen)
        depth[:, 4] = -1.0  # a vertex behind the camera drops its triangle
        faces = torch.arange(3 * n_tri).reshape(n_tri, 3)
        keep = torch.rand(B, n_tri, generator=gen) > 0.2
        face, decided = check_against_reference(screen, depth, faces, (H, W), keep if trial % 3 == 0 else None)
        assert decided.float().mean() > 0.6  # most pixels have one clear answer: the test has teeth
        assert not (face == 1).any()  # triangle 1 has vertex 4, behind the camera
        assert len(face[0].unique()) > 6  # many triangles are drawn, occluding each other


def test_rasterizer_lattice_has_no_cracks_and_occludes():
    # A lattice with integer vertices: shared edges pass exactly through pixel centres.
    rows, cols, H, W = 5, 7, 13, 19
    faces = lattice_faces(rows, cols)
    pix = lattice_pixels(rows, cols, 18, 12) + 0.5  # vertices at integer pixels 0 .. 18, 0 .. 12
    gen = torch.Generator().manual_seed(0)
    jitter = torch.randint(-1, 2, (rows, cols, 2), generator=gen).float()
    jitter[[0, -1], :, 1] = 0
    jitter[:, [0, -1], 0] = 0
    sheet = (pix + jitter).reshape(1, -1, 2)
    depth = 5.0 + torch.rand(1, rows * cols, generator=gen)
    face, _ = check_against_reference(sheet, depth, faces, (H, W))
    assert (face >= 0).all()  # the sheet covers its whole rectangle: no pixel falls through an edge
    # A second, nearer sheet over part of the image occludes the first; a farther one does not.
    small = lattice_pixels(3, 4, 8, 6).reshape(1, -1, 2) + 3.0
    for z_small, wins in ((2.0, True), (50.0, False)):
        screen = torch.cat([sheet, small], 1)
        z = torch.cat([depth, torch.full((1, 12), z_small)], 1)
        both = torch.cat([faces, lattice_faces(3, 4) + rows * cols])
        face, _ = check_against_reference(screen, z, both, (H, W))
        inner = face.reshape(H, W)[4:8, 4:10]
        assert ((inner >= len(faces)) == wins).all()


def test_rasterizer_big_and_small_triangles_in_several_passes(monkeypatch):
    import vrkit.render.mesh as mesh

    monkeypatch.setattr(mesh, "_MAX_PAIRS", 50)  # many passes, and blocks larger than a pass
    gen = torch.Generator().manual_seed(5)
    big = torch.tensor([[[-5.0, -5.0], [40.0, -2.0], [-3.0, 30.0]]])
    small = torch.rand(1, 30, 2, generator=gen) * 4 + torch.rand(1, 10, 1, 2, generator=gen).repeat(1, 1, 3, 1).reshape(1, 30, 2) * 18
    screen = torch.cat([big, small], 1)
    depth = torch.cat([torch.full((1, 3), 30.0), 1 + torch.rand(1, 30, generator=gen)], 1)
    faces = torch.arange(33).reshape(11, 3)
    face, _ = check_against_reference(screen, depth, faces, (20, 22))
    assert (face == 0).float().mean() > 0.5 and (face > 0).any()


class _AnyModel:
    """A camera model the renderer does not recognise: forces its generic (model.project) path."""

    def __init__(self, model):
        self.model = model

    def project(self, x):
        return self.model.project(x)

    def unproject(self, uv):
        return self.model.unproject(uv)


def test_pinhole_fast_path_equals_the_generic_path_with_gradients():
    torch.manual_seed(2)
    src = PinholeModel(30.0, 28.0, 19.5, 11.5)
    tgt = PinholeModel(26.0, 27.0, 18.0, 12.5)
    depth = (3.0 + 10.0 * torch.rand(2, 4, 6, dtype=torch.float64)).requires_grad_()
    raw = (0.5 * torch.randn(2, 4, 6, 2, dtype=torch.float64)).requires_grad_()
    T = torch.cat([pose(torch.as_tensor(rotation_y(0.08)), (0.4, -0.2, 0.3), dtype=torch.float64),
                   pose(torch.as_tensor(rotation_y(-0.05)), (-0.3, 0.1, -0.2), dtype=torch.float64)])
    tex = texture(2, torch.float64)
    weights = torch.rand(2, 4, H, W, dtype=torch.float64)
    outs = []
    # Item 1 renders into another camera: per-item target models, and per-item source ones.
    tgt2 = PinholeModel(33.0, 30.0, 20.5, 10.0)
    for s_model, t_model in (([src, src], [tgt, tgt2]), ([_AnyModel(src)] * 2, [_AnyModel(tgt), _AnyModel(tgt2)])):
        verts, faces = lattice_mesh(src, depth, bounded_offsets(raw, W, H), W, H)
        out = render_mesh(verts, faces, tex, s_model, t_model, T, (H, W))
        loss = (torch.cat([out.image, out.depth], 1) * weights).sum()
        outs.append((out, *torch.autograd.grad(loss, (depth, raw))))
    (a, ga, ra), (b, gb, rb) = outs
    assert a.mask.float().mean() > 0.5
    assert torch.equal(a.face, b.face) and torch.equal(a.mask, b.mask)
    torch.testing.assert_close(a.image, b.image, atol=1e-9, rtol=0)
    torch.testing.assert_close(a.depth, b.depth, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(ga, gb, atol=1e-8, rtol=1e-7)
    torch.testing.assert_close(ra, rb, atol=1e-8, rtol=1e-7)
