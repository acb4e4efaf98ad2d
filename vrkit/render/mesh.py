"""A differentiable renderer for lattice meshes: a grid of vertices over an image, textured by it.

Worldsheet-style view synthesis lays a ``rows x cols`` lattice of vertices over a source image,
gives each vertex a depth and a small in-plane offset, and renders the resulting sheet from
another camera. This module holds the geometry shared by every lattice-mesh synthesizer:

- :func:`lattice_pixels`, :func:`lattice_faces`: the lattice in source pixels and its triangles.
- :func:`bounded_offsets`, :func:`inverse_depth`: the bounded parameterisations of network outputs.
- :func:`lattice_vertices`: vertices in the source camera frame from pixels and depths.
- :func:`rasterize`: which triangle is nearest at each target pixel (a z-buffer, no gradients).
- :func:`render_mesh`: colour, depth and coverage in the target camera, differentiable with
  respect to the vertices (hence to depths and offsets) and to the texture.

Design (pure torch, batched, any device): vertices are projected into the target camera with its
camera model (pinhole or f-theta); every triangle is expanded into the target pixels of its
bounding box, tested with screen-space barycentrics and depth-tested with one ``scatter_reduce``
(``amin`` over a packed ``(depth, triangle)`` key). That selection is discrete, so it runs without
autograd. The differentiable part touches one triangle per pixel only: the pixel's ray is
intersected with the winning triangle's plane in 3D, giving the exact surface point, its depth in
the target and, projected into the source camera, its texture coordinate (projective texturing:
the colour of a surface point is what the source camera saw there). Hence an identity camera
returns the input exactly and a plane renders as the analytic plane-induced homography.

Convention:
    Pixel ``(col, row)`` has its centre at ``(col, row)`` (OpenCV); an image of width W spans
    ``u in [-0.5, W - 0.5]``. Depth is camera z (along the optical axis), as in ``Frame.depth``.
    ``source_to_target`` maps source-camera coordinates to target-camera coordinates (4x4).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F

from vrkit.errors import ShapeError

__all__ = [
    "MeshRender",
    "lattice_pixels",
    "lattice_faces",
    "bounded_offsets",
    "inverse_depth",
    "lattice_vertices",
    "lattice_mesh",
    "rasterize",
    "render_mesh",
]

# Packed z-buffer key: the depth's float32 bits (monotone for positive floats) above 31 bits of
# triangle id, so a single integer amin finds the nearest triangle and breaks ties by id.
_ID_BITS = 31
_NO_HIT = torch.iinfo(torch.int64).max
# Candidate (triangle, pixel) pairs handled at once; bounds the rasterizer's memory.
_MAX_PAIRS = 1 << 22


class MeshRender(NamedTuple):
    """The output of :func:`render_mesh`.

    Shapes:
        ``image [B, C, H, W]`` (0 where not covered), ``depth [B, 1, H, W]`` (target camera z,
        0 where not covered), ``mask [B, 1, H, W]`` bool (a triangle covers the pixel and its
        texture coordinate lies inside the valid source image), ``face [B, H, W]`` int64 (the
        triangle index, -1 for none).
    """

    image: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    face: torch.Tensor


def lattice_pixels(rows: int, cols: int, width: int, height: int, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Source-pixel positions ``[rows, cols, 2]`` (u, v) of an evenly spaced lattice covering the image.

    Corner vertices sit on the image corners ``(-0.5, -0.5)`` and ``(W - 0.5, H - 0.5)``, so the
    mesh covers every pixel; cells are ``W / (cols - 1)`` by ``H / (rows - 1)`` pixels (non-square
    images and cells are fine).
    """
    if rows < 2 or cols < 2:
        raise ShapeError(f"a lattice needs at least 2 x 2 vertices, got {rows} x {cols}")
    v = torch.linspace(-0.5, height - 0.5, rows, dtype=dtype, device=device)
    u = torch.linspace(-0.5, width - 0.5, cols, dtype=dtype, device=device)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], -1)


def lattice_faces(rows: int, cols: int, device=None) -> torch.Tensor:
    """Triangles ``[2 (rows - 1)(cols - 1), 3]`` (int64 vertex indices, row-major vertices).

    Each cell ``(i, j)`` is split along its main diagonal into ``(a, b, d)`` and ``(a, d, c)`` with
    ``a`` top-left, ``b`` top-right, ``c`` bottom-left, ``d`` bottom-right.
    """
    i, j = torch.meshgrid(torch.arange(rows - 1, device=device), torch.arange(cols - 1, device=device), indexing="ij")
    a = (i * cols + j).reshape(-1)
    b, c = a + 1, a + cols
    d = c + 1
    return torch.cat([torch.stack([a, b, d], -1), torch.stack([a, d, c], -1)], 0)


def bounded_offsets(raw: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """In-plane vertex offsets in pixels from unbounded values ``raw [..., rows, cols, 2]``.

    ``tanh`` keeps every offset within half a cell along each axis (so a vertex never passes its
    neighbour), and border vertices slide along the border only, so the mesh keeps covering the
    whole source image.
    """
    rows, cols = raw.shape[-3], raw.shape[-2]
    cell = raw.new_tensor([width / (cols - 1), height / (rows - 1)])
    off = torch.tanh(raw) * (0.5 * cell)
    keep = torch.ones(rows, cols, 2, dtype=raw.dtype, device=raw.device)
    keep[:, 0, 0] = keep[:, -1, 0] = 0.0
    keep[0, :, 1] = keep[-1, :, 1] = 0.0
    return off * keep


def inverse_depth(raw: torch.Tensor, near: float, far: float) -> torch.Tensor:
    """Depth in ``(near, far)`` metres from unbounded ``raw``: a sigmoid spread evenly in inverse depth.

    ``1 / z = 1 / far + sigmoid(raw) (1 / near - 1 / far)``: disparity, not depth, is what image
    motion measures, so near and far vertices get comparable resolution.
    """
    s = torch.sigmoid(raw)
    return 1.0 / (1.0 / far + s * (1.0 / near - 1.0 / far))


def _models(models, batch: int) -> list:
    seq = list(models) if isinstance(models, (list, tuple)) else [models] * batch
    if len(seq) != batch:
        raise ShapeError(f"expected one camera model per batch item ({batch}), got {len(seq)}")
    return seq


def _per_item(fn_name: str, models: list, x: torch.Tensor):
    """Apply ``model.<fn_name>`` item by item (one call when all items share a model)."""
    if all(m is models[0] or m == models[0] for m in models):
        return getattr(models[0], fn_name)(x)
    outs = [getattr(m, fn_name)(x[b]) for b, m in enumerate(models)]
    if isinstance(outs[0], tuple):
        return tuple(torch.stack(parts) for parts in zip(*outs))
    return torch.stack(outs)


def lattice_vertices(models, pixels: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Source-camera points ``[B, V, 3]`` at source pixels ``pixels [B, V, 2]`` and camera-z ``depth [B, V]``.

    ``models`` is one camera model (``PinholeModel`` / ``FThetaModel``) or one per batch item.
    """
    rays = _per_item("unproject", _models(models, pixels.shape[0]), pixels)
    return rays * (depth / rays[..., 2].clamp_min(1e-6)).unsqueeze(-1)


def lattice_mesh(models, depth: torch.Tensor, offsets: torch.Tensor | None, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The lattice mesh of images ``width x height``: ``(vertices [B, V, 3], faces [F, 3])``.

    Args:
        models: the source camera model(s), one or one per batch item.
        depth: ``[B, rows, cols]`` camera-z depth of each vertex (metres).
        offsets: ``[B, rows, cols, 2]`` in-plane offsets in pixels (see :func:`bounded_offsets`), or None.
    """
    B, rows, cols = depth.shape
    pixels = lattice_pixels(rows, cols, width, height, dtype=depth.dtype, device=depth.device).expand(B, -1, -1, -1)
    if offsets is not None:
        pixels = pixels + offsets
    vertices = lattice_vertices(models, pixels.reshape(B, -1, 2), depth.reshape(B, -1))
    return vertices, lattice_faces(rows, cols, device=depth.device)


def rasterize(
    screen: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    size: tuple[int, int],
    keep: torch.Tensor | None = None,
) -> torch.Tensor:
    """The nearest triangle at every pixel centre: ``face [B, H, W]`` int64, -1 where none.

    Args:
        screen: ``[B, V, 2]`` vertex positions in target pixels.
        depth: ``[B, V]`` vertex depths in the target camera (positive in front).
        faces: ``[F, 3]`` vertex indices.
        size: ``(H, W)`` of the target image.
        keep: optional ``[B, F]`` bool, triangles allowed to render.

    Pixels on a shared edge are inside both triangles (inclusive test, so no cracks); the depth
    test interpolates ``1 / z`` with screen barycentrics, exact for a pinhole target. No autograd.
    """
    H, W = size
    B, n_faces = screen.shape[0], faces.shape[0]
    with torch.no_grad():
        s = screen.detach().float()[:, faces]  # [B, F, 3, 2]
        z = depth.detach().float()[:, faces]  # [B, F, 3]
        e1, e2 = s[:, :, 1] - s[:, :, 0], s[:, :, 2] - s[:, :, 0]
        area = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
        ok = (z > 0).all(-1) & (area.abs() > 1e-9) & torch.isfinite(s).all(-1).all(-1)
        if keep is not None:
            ok &= keep
        lo = s.amin(2).ceil()
        hi = s.amax(2).floor()
        lo = torch.maximum(lo, lo.new_zeros(()))
        hi = torch.minimum(hi, torch.tensor([W - 1.0, H - 1.0], device=s.device))
        extent = (hi - lo + 1).clamp_min(0)
        ok &= (extent > 0).all(-1)
        b_idx, f_idx = ok.nonzero(as_tuple=True)
        best = torch.full((B * H * W,), _NO_HIT, dtype=torch.int64, device=s.device)
        if b_idx.numel():
            # Barycentrics and 1/z are affine in screen space: per triangle, rows (a, b, c) of
            # a*u + b*v + c for w0, w1, w2 and 1/z, so a candidate pixel costs one gather.
            sk, zk, ak = s[b_idx, f_idx], z[b_idx, f_idx], area[b_idx, f_idx]
            x, y = sk[..., 0], sk[..., 1]  # [T, 3]
            i1, i2 = [1, 2, 0], [2, 0, 1]
            ca = (y[:, i1] - y[:, i2]) / ak[:, None]
            cb = (x[:, i2] - x[:, i1]) / ak[:, None]
            cc = (x[:, i1] * y[:, i2] - x[:, i2] * y[:, i1]) / ak[:, None]
            coef = torch.stack([ca, cb, cc], -1)  # [T, 3 (w0, w1, w2), 3 (a, b, c)]
            coef_z = (coef / zk[..., None]).sum(1, keepdim=True)  # 1/z = sum_i w_i / z_i
            coef = torch.cat([coef, coef_z], 1).reshape(-1, 12)
            wx = extent[b_idx, f_idx, 0].long()
            counts = wx * extent[b_idx, f_idx, 1].long()
            ends = counts.cumsum(0)
            ids = b_idx * n_faces + f_idx
            pix0 = b_idx * (H * W) + lo[b_idx, f_idx, 1].long() * W + lo[b_idx, f_idx, 0].long()
            lo_k = lo[b_idx, f_idx]
            start = 0
            while start < len(counts):
                # A chunk of triangles with at most _MAX_PAIRS candidate pixels (at least one triangle).
                base = int(ends[start - 1]) if start else 0
                stop = int(torch.searchsorted(ends, torch.tensor(base + _MAX_PAIRS, device=ends.device), right=True))
                stop = max(stop, start + 1)
                part = slice(start, stop)
                _raster_chunk(best, coef[part], lo_k[part], wx[part], counts[part], ids[part], pix0[part], W)
                start = stop
        face = torch.where(best == _NO_HIT, torch.full_like(best, -1), best & ((1 << _ID_BITS) - 1))
        face = torch.where(face >= 0, face % n_faces, face)
    return face.reshape(B, H, W)


def _raster_chunk(best, coef, lo, wx, counts, ids, pix0, W: int) -> None:
    tri = torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)
    first = torch.cumsum(counts, 0) - counts
    local = torch.arange(int(counts.sum()), device=counts.device) - first[tri]
    w = wx[tri]
    dy = torch.div(local, w, rounding_mode="floor")
    dx = local - dy * w
    c = coef[tri]  # [P, 12]
    l = lo[tri]
    px = l[:, 0] + dx.to(c.dtype)
    py = l[:, 1] + dy.to(c.dtype)
    vals = c.view(-1, 4, 3)
    vals = vals[..., 0] * px[:, None] + vals[..., 1] * py[:, None] + vals[..., 2]  # [P, 4]
    inside = (vals[:, :3] >= -1e-5).all(-1) & (vals[:, 3] > 0)
    # No compaction (masked selects cost more than they save): outside pairs get the no-hit key.
    d = (1.0 / vals[:, 3].clamp_min(1e-12)).contiguous()
    key = (d.view(torch.int32).long() << _ID_BITS) | ids[tri]
    key = torch.where(inside, key, torch.full_like(key, _NO_HIT))
    pix = pix0[tri] + dy * W + dx
    best.scatter_reduce_(0, pix, key, reduce="amin")


def render_mesh(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    texture: torch.Tensor,
    source_models,
    target_models,
    source_to_target: torch.Tensor,
    size: tuple[int, int],
    *,
    texture_mask: torch.Tensor | None = None,
    near: float = 0.05,
    max_depth_ratio: float | None = None,
) -> MeshRender:
    """Render textured meshes from target cameras.

    Args:
        vertices: ``[B, V, 3]`` mesh vertices in the source camera frame (gradients flow to them).
        faces: ``[F, 3]`` int64 vertex indices, shared by the batch.
        texture: ``[B, C, H_s, W_s]`` source images; a surface point takes the colour the source
            camera saw at its projection (bilinear, differentiable).
        source_models, target_models: camera models (``PinholeModel`` / ``FThetaModel``), one for
            the batch or one per item.
        source_to_target: ``[B, 4, 4]`` rigid transforms from source- to target-camera coordinates.
        size: ``(H, W)`` of the target images.
        texture_mask: optional ``[B, 1, H_s, W_s]`` bool, where the texture is valid (e.g. a
            fisheye's lens circle); texture coordinates outside it are not covered.
        near: vertices closer than this (metres, target z) drop their triangles.
        max_depth_ratio: if set, triangles whose vertex depths (source z) differ by more than this
            factor are dropped: they are the sheet stretched across a depth edge, and dropping them
            leaves an honest hole instead of a smear.

    Returns:
        :class:`MeshRender` with ``image``, ``depth``, ``mask`` and ``face``.

    Convention:
        See the module docstring. Rasterising straight triangles after projecting the vertices is
        exact for pinhole targets; for an f-theta target the triangle edges are straightened in
        the image, while the surface point of a pixel is still exact for its triangle.

    Example:
        >>> from vrkit.rig.models import PinholeModel
        >>> cam = PinholeModel(40.0, 40.0, 31.5, 15.5)
        >>> pix = lattice_pixels(5, 9, 64, 32).reshape(1, -1, 2)
        >>> verts = lattice_vertices(cam, pix, torch.full((1, 45), 10.0))
        >>> out = render_mesh(verts, lattice_faces(5, 9), torch.rand(1, 3, 32, 64), cam, cam, torch.eye(4)[None], (32, 64))
        >>> bool(out.mask.all()), out.image.shape
        (True, torch.Size([1, 3, 32, 64]))
    """
    B, V, _ = vertices.shape
    H, W = size
    Hs, Ws = texture.shape[-2:]
    if texture.shape[0] != B or source_to_target.shape != (B, 4, 4):
        raise ShapeError(
            f"render_mesh: expected texture [{B}, C, H, W] and source_to_target [{B}, 4, 4], "
            f"got {list(texture.shape)} and {list(source_to_target.shape)}"
        )
    src_models, tgt_models = _models(source_models, B), _models(target_models, B)
    T = source_to_target.to(vertices.dtype)
    R, t = T[:, :3, :3], T[:, :3, 3]
    verts_t = vertices @ R.transpose(-1, -2) + t[:, None]
    screen, in_view = _per_item("project", tgt_models, verts_t)
    z_t = torch.where(in_view & (verts_t[..., 2] > near), verts_t[..., 2], torch.zeros_like(verts_t[..., 2]))
    keep = None
    if max_depth_ratio is not None:
        zs = vertices[..., 2].detach()[:, faces]
        keep = zs.amax(-1) <= max_depth_ratio * zs.amin(-1).clamp_min(1e-6)
    face = rasterize(screen, z_t, faces, (H, W), keep)

    # The differentiable part, dense over the target pixels: each pixel meets its triangle's plane.
    # Planes n . X = c per triangle, moved to the target frame (X_t = R X_s + t):
    # (R n) . X_t = c + (R n) . t. A per-pixel gather of 4 numbers is all autograd has to undo.
    covered = face >= 0
    n_faces = faces.shape[0]
    tri = vertices[:, faces]  # [B, F, 3, 3], source frame
    n = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    c = (n * tri[:, :, 0]).sum(-1)
    n_t = n @ R.transpose(-1, -2)
    c_t = c + (n_t * t[:, None]).sum(-1)
    planes = torch.cat([n_t, c_t[..., None]], -1).reshape(B * n_faces, 4)
    index = (face.clamp_min(0) + torch.arange(B, device=face.device).view(B, 1, 1) * n_faces).reshape(-1)
    plane = planes[index].reshape(B, H, W, 4)
    pix = torch.stack(torch.meshgrid(torch.arange(H, dtype=vertices.dtype, device=vertices.device),
                                     torch.arange(W, dtype=vertices.dtype, device=vertices.device), indexing="ij")[::-1], -1)
    if all(m is tgt_models[0] or m == tgt_models[0] for m in tgt_models):
        rays = tgt_models[0].unproject(pix).expand(B, H, W, 3)
    else:
        rays = torch.stack([m.unproject(pix) for m in tgt_models])
    denom = (plane[..., :3] * rays).sum(-1)
    denom = torch.where(denom.abs() < 1e-12, torch.full_like(denom, 1e-12), denom)
    s = plane[..., 3] / denom  # ray parameter of the surface point (target origin)
    point_t = s[..., None] * rays
    depth = point_t[..., 2]
    point_s = (point_t - t[:, None, None]) @ R[:, None]  # R^T (X_t - t), as row vectors
    uv_s, src_in_view = _per_item("project", src_models, point_s)
    ok = covered & (s > 0) & src_in_view & (uv_s[..., 0] >= -0.5) & (uv_s[..., 0] <= Ws - 0.5) & (uv_s[..., 1] >= -0.5) & (uv_s[..., 1] <= Hs - 0.5)
    norm = torch.stack([(uv_s[..., 0] + 0.5) / Ws * 2 - 1, (uv_s[..., 1] + 0.5) / Hs * 2 - 1], -1).to(texture.dtype)
    grid = torch.where(ok[..., None], norm, torch.full_like(norm, -2.0))
    # border padding: a sample in the outer half pixel repeats the edge instead of fading to black.
    image = F.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=False)
    mask = ok
    if texture_mask is not None:
        seen = F.grid_sample(texture_mask.to(texture.dtype), grid, mode="nearest", padding_mode="zeros", align_corners=False)
        mask = mask & (seen[:, 0] > 0.5)
    maskf = mask[:, None].to(texture.dtype)
    depth = torch.where(mask, depth, torch.zeros_like(depth))
    return MeshRender(image * maskf, depth[:, None], mask[:, None], face)
