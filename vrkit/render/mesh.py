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
camera model (pinhole or f-theta). The rasterizer groups triangles by bounding-box size and
handles each group as one dense block of broadcast arithmetic: per pixel row, the span inside a
triangle (screen-space barycentrics and ``1/z`` are affine); a single ``scatter_reduce`` (``amin``
over a packed ``(depth, triangle)`` key) keeps the nearest. That selection is discrete, so it runs
without autograd. The differentiable part touches one triangle per pixel only: the pixel's ray is
intersected with the winning triangle's plane in 3D (3 numbers per triangle, ``g = n / c`` of its
plane ``n . X = c`` in the target frame, so ``1 / distance = g . ray``), giving the exact surface
point, its depth in the target and, projected into the source camera, its texture coordinate
(projective texturing: the colour of a surface point is what the source camera saw there). For
pinhole sources that projection is a per-pixel constant minus a multiple of ``g . ray`` and its
backward is fused by hand; other models go through their ``project`` with autograd. Hence an
identity camera returns the input exactly and a plane renders as the analytic plane-induced
homography.

Convention:
    Pixel ``(col, row)`` has its centre at ``(col, row)`` (OpenCV); an image of width W spans
    ``u in [-0.5, W - 0.5]``. Depth is camera z (along the optical axis), as in ``Frame.depth``.
    ``source_to_target`` maps source-camera coordinates to target-camera coordinates (4x4).
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F

from vrkit.errors import ShapeError
from vrkit.rig.models import PinholeModel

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
# The key of a candidate pixel outside its triangle: depth +inf. Every real hit sorts before it.
_MISS = 0x7F800000 << _ID_BITS
# Candidate (triangle, pixel) pairs handled at once; bounds the rasterizer's memory.
_MAX_PAIRS = 1 << 22
# What one more rasterizer pass (a dozen tensor ops) costs, in candidate pixels of padding.
_PASS_COST = 1 << 16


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
        hit, gid = _nearest_faces(screen, depth, faces, size, keep)
        face = _face_of_pixel(hit, gid, B, H * W, n_faces)
    return face.reshape(B, H, W)


def _face_of_pixel(hit: torch.Tensor, gid: torch.Tensor, B: int, pixels: int, n_faces: int) -> torch.Tensor:
    """Per-item face ids from :func:`_nearest_faces`' ``b * F + face`` (-1 where nothing was hit)."""
    offset = torch.arange(B, device=gid.device).repeat_interleave(pixels) * n_faces
    return torch.where(hit, gid - offset, torch.full_like(gid, -1))


def _nearest_faces(screen, depth, faces, size, keep) -> tuple[torch.Tensor, torch.Tensor]:
    """Z-buffer over flattened pixels ``B * H * W``: ``(hit bool, b * F + face int64)``, garbage where not hit."""
    H, W = size
    B, V = depth.shape
    n_faces = faces.shape[0]
    # Per-vertex columns [B F] of the three corners: small 1-D arithmetic, no gathers per pixel.
    corner = (faces.T[:, None] + torch.arange(B, device=faces.device)[:, None] * V).reshape(3, -1)  # [3, B F]
    xy = screen.detach().float().reshape(-1, 2).T  # [2, B V]
    x0, x1, x2 = xy[0].index_select(0, corner.reshape(-1)).reshape(3, -1)
    y0, y1, y2 = xy[1].index_select(0, corner.reshape(-1)).reshape(3, -1)
    z = depth.detach().float().reshape(-1).index_select(0, corner.reshape(-1)).reshape(3, -1)
    # Barycentrics and 1/z are affine in screen space: rows (a, b, c) of a*u + b*v + c per
    # triangle for w0, w1, w2 (edge functions over twice the signed area) and 1/z.
    ca = torch.stack([y1 - y2, y2 - y0, y0 - y1])
    cb = torch.stack([x2 - x1, x0 - x2, x1 - x0])
    cc = torch.stack([x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0])
    area = cc.sum(0)
    lo_x = torch.minimum(torch.minimum(x0, x1), x2).ceil_().clamp_min_(0)
    lo_y = torch.minimum(torch.minimum(y0, y1), y2).ceil_().clamp_min_(0)
    ext_x = (torch.maximum(torch.maximum(x0, x1), x2).floor_().clamp_max_(W - 1) - lo_x + 1).clamp_min_(0)
    ext_y = (torch.maximum(torch.maximum(y0, y1), y2).floor_().clamp_max_(H - 1) - lo_y + 1).clamp_min_(0)
    # NaN coordinates fail every comparison below; +-inf ones are caught by the finite area.
    ok = (torch.minimum(torch.minimum(z[0], z[1]), z[2]) > 0) & (area.abs() > 1e-9) & torch.isfinite(area)
    ok &= (ext_x > 0) & (ext_y > 0)
    if keep is not None:
        ok &= keep.reshape(-1)
    best = torch.full((B * H * W,), _NO_HIT, dtype=torch.int64, device=xy.device)
    tri = ok.nonzero()[:, 0]
    if tri.numel():
        inv_area = 1.0 / area[tri]
        coef = torch.stack([ca, cb, cc], -1)[:, tri] * inv_area[None, :, None]  # [3 (w0, w1, w2), T, 3 (a, b, c)]
        coef_z = (coef / z[:, tri, None]).sum(0, keepdim=True)  # 1/z = sum_i w_i / z_i
        # The inclusive tolerance of the inside test moves into the constant: w_i + 1e-5 >= 0.
        coef[:, :, 2] += 1e-5
        coef = torch.cat([coef, coef_z], 0).transpose(0, 1)  # [T, 4, 3]
        lo = torch.stack([lo_x[tri], lo_y[tri]], -1)
        ext = torch.stack([ext_x[tri], ext_y[tri]], -1).long()  # [T, 2] (columns, rows) of the clipped box
        pix0 = torch.div(tri, n_faces, rounding_mode="floor") * (H * W) + lo[:, 1].long() * W + lo[:, 0].long()
        order, blocks = _blocks(ext)
        coef, lo, ext, tri, pix0 = coef[order], lo[order], ext[order], tri[order], pix0[order]
        start = 0
        for n, bh, bw in blocks:
            per = max(1, _MAX_PAIRS // (bh * bw))  # triangles per pass: bounds the memory
            for a in range(start, start + n, per):
                b = min(a + per, start + n)
                _raster_block(best, coef[a:b], lo[a:b], ext[a:b], tri[a:b], pix0[a:b], bh, bw, W)
            start += n
    # Keys at or above the packed +inf depth are candidates that missed, or untouched pixels.
    return best < _MISS, best & ((1 << _ID_BITS) - 1)


def _blocks(ext: torch.Tensor) -> tuple[torch.Tensor, list[tuple[int, int, int]]]:
    """Group triangles by bounding-box size: ``(order, [(count, rows, cols), ...])`` in that order.

    Each group is rasterised as one dense ``[count, rows, cols]`` block of broadcast arithmetic
    (the largest box of the group). Exact sizes are merged, smallest first, while the padding
    this adds costs less than another pass (:data:`_PASS_COST` candidate pixels).
    """
    width = int(ext[:, 0].max()) + 1
    sizes, inverse, counts = torch.unique(ext[:, 1] * width + ext[:, 0], return_inverse=True, return_counts=True)
    combos = [(int(c), int(k) // width, int(k) % width) for k, c in zip(sizes.tolist(), counts.tolist())]
    rank = sorted(range(len(combos)), key=lambda i: combos[i][1] * combos[i][2])
    groups: list[list[int]] = []  # [count, rows, cols]
    label = [0] * len(combos)
    for i in rank:
        n, h, w = combos[i]
        if groups:
            g = groups[-1]
            merged = (g[0] + n) * max(g[1], h) * max(g[2], w)
            if merged <= g[0] * g[1] * g[2] + n * h * w + _PASS_COST:
                g[0], g[1], g[2] = g[0] + n, max(g[1], h), max(g[2], w)
                label[i] = len(groups) - 1
                continue
        groups.append([n, h, w])
        label[i] = len(groups) - 1
    group_of = torch.tensor(label, device=ext.device)[inverse]
    order = torch.argsort(group_of, stable=True)
    return order, [(n, h, w) for n, h, w in groups]


def _raster_block(best, coef, lo, ext, ids, pix0, bh: int, bw: int, W: int) -> None:
    """Depth-test ``T`` triangles over ``bh x bw`` pixel blocks anchored at their boxes' corners ``lo``."""
    dev, dt = coef.device, coef.dtype
    ax = torch.arange(bw, device=dev)
    ay = torch.arange(bh, device=dev)
    inf = torch.full((), float("inf"), dtype=dt, device=dev)
    px = lo[:, :1] + ax.to(dt)  # [T, bw]
    py = lo[:, 1:] + ay.to(dt)  # [T, bh]
    # Each affine function is a*u + r(v) with r = b*v + c. On a pixel row, w_i + 1e-5 >= 0 (the
    # 3 barycentrics) and 1/z >= 0 each hold on one side of a bound u = -r / a: the triangle's
    # span of the row is [max of the lower bounds, min of the upper ones], found per row, not per pixel.
    a = coef[:, :, 0, None]  # [T, 4, 1]
    r = torch.addcmul(coef[:, :, 2, None], coef[:, :, 1, None], py[:, None, :])  # [T, 4, bh]
    bound = -r / a
    lower = torch.where(a > 0, bound, torch.where((a == 0) & (r < 0), inf, -inf)).amax(1)  # [T, bh]
    upper = torch.where(a < 0, bound, inf).amin(1)
    # Rows past the triangle's (clipped) box are empty; spans end at the box's last column.
    lower = torch.where(ay < ext[:, 1:], lower, inf)
    upper = torch.minimum(upper, px.gather(1, ext[:, :1] - 1))
    pu = px[:, None, :]
    inside = (pu >= lower[..., None]) & (pu <= upper[..., None])  # [T, bh, bw]
    inv_z = (coef[:, 3, 0, None] * px)[:, None, :] + r[:, 3, :, None]
    # Outside pixels get 1/z = 0, i.e. depth +inf, a key that sorts after every real hit (the
    # clamp keeps a rounding-negative 1/z at the very edge of a span from sorting first).
    d = torch.where(inside, inv_z, torch.zeros((), dtype=dt, device=dev)).clamp_min_(0).reciprocal_()
    key = d.view(torch.int32).long()
    key <<= _ID_BITS
    key |= ids[:, None, None]
    ix = torch.minimum(ax, ext[:, :1] - 1)  # in-box pixels (out-of-box ones carry +inf keys)
    iy = torch.minimum(ay, ext[:, 1:] - 1)
    pix = (pix0[:, None] + iy * W)[:, :, None] + ix[:, None, :]
    best.scatter_reduce_(0, pix.reshape(-1), key.reshape(-1), reduce="amin")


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
    with torch.no_grad():
        hit, gid = _nearest_faces(screen, z_t, faces, (H, W), keep)
        n_faces = faces.shape[0]
        # Pixels without a triangle read an all-zero plane (row B * F), which no ray meets.
        index = torch.where(hit, gid, torch.full_like(gid, B * n_faces))
        face = _face_of_pixel(hit, gid, B, H * W, n_faces).reshape(B, H, W)

    # The differentiable part, dense over the target pixels: each pixel's ray meets its triangle's
    # plane. A plane n . X = c (source frame) is n_t . X_t = c_t in the target (X_t = R X_s + t);
    # as g = n_t / c_t, the ray X_t = s r meets it at 1 / s = g . r. A per-pixel gather of these 3
    # numbers is all autograd has to undo.
    tri = vertices[:, faces]  # [B, F, 3, 3], source frame
    n = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    n_t = n @ R.transpose(-1, -2)
    c_t = (n * tri[:, :, 0]).sum(-1) + (n_t * t[:, None]).sum(-1)
    # A plane through the target camera's centre is seen edge-on: it covers nothing (g = 0).
    seen = c_t.abs() > 1e-12 * n_t.detach().abs().sum(-1)
    g = n_t * (seen / torch.where(seen, c_t, torch.ones_like(c_t)))[..., None]
    g = torch.cat([g.reshape(B * n_faces, 3).T, g.new_zeros(3, 1)], 1)  # [3, B F + 1]: one row per component
    rays = _target_rays(tgt_models, H, W, vertices.dtype, vertices.device)  # [B or 1, 3, H W]
    index = index.reshape(B, H * W)
    if all(isinstance(m, PinholeModel) for m in src_models):
        grid, depth, ok = _pinhole_texcoords(g, index, rays, src_models, R, t, (Hs, Ws))
    else:
        grid, depth, ok = _model_texcoords(g, index, rays, src_models, R, t, (Hs, Ws))
    grid = grid.reshape(B, H, W, 2).to(texture.dtype)
    depth, mask = depth.reshape(B, 1, H, W), ok.reshape(B, 1, H, W)
    # border padding: a sample in the outer half pixel repeats the edge instead of fading to black.
    image = F.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=False)
    if texture_mask is not None:
        inside = F.grid_sample(texture_mask.to(texture.dtype), grid, mode="nearest", padding_mode="zeros", align_corners=False)
        mask = mask & (inside > 0.5)
        depth = torch.where(mask, depth, torch.zeros_like(depth))
    return MeshRender(image * mask.to(texture.dtype), depth, mask, face)


def _target_rays(models: list, H: int, W: int, dtype, device) -> torch.Tensor:
    """Unit rays ``[B or 1, 3, H W]`` through the target pixel centres (cached per camera model)."""
    if all(m is models[0] or m == models[0] for m in models):
        return _pixel_rays(models[0], H, W, dtype, device)[None]
    return torch.stack([_pixel_rays(m, H, W, dtype, device) for m in models])


def _pixel_rays(model, H: int, W: int, dtype, device) -> torch.Tensor:
    try:
        return _cached_rays(model, H, W, dtype, torch.device(device))
    except TypeError:  # an unhashable third-party model: no cache
        return _cached_rays.__wrapped__(model, H, W, dtype, torch.device(device))


@functools.lru_cache(maxsize=16)
def _cached_rays(model, H: int, W: int, dtype, device) -> torch.Tensor:
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=device), torch.arange(W, dtype=dtype, device=device), indexing="ij")
    return model.unproject(torch.stack([u, v], -1).reshape(-1, 2)).detach().T.contiguous()


def _normalizer(size: tuple[int, int], dtype, device) -> torch.Tensor:
    """The 3x3 map from homogeneous source pixels to ``grid_sample``'s ``[-1, 1]`` (align_corners=False)."""
    Hs, Ws = size
    return torch.tensor([[2.0 / Ws, 0.0, 1.0 / Ws - 1.0], [0.0, 2.0 / Hs, 1.0 / Hs - 1.0], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def _inverse_distance(g: torch.Tensor, index: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """``w = g . r`` per pixel ``[B, P]``: the pixel's triangle plane ``g [3, B F + 1]`` met by its ray."""
    B, P = index.shape
    gx, gy, gz = g.index_select(1, index.reshape(-1)).reshape(3, B, P)
    return torch.addcmul(torch.addcmul(gx * rays[:, 0], gy, rays[:, 1]), gz, rays[:, 2])


def _pinhole_texcoords(g, index, rays, src_models, R, t, size):
    """Texture coordinates for pinhole sources: ``(grid [B, P, 2], depth [B, P], ok [B, P])``.

    With ``w = g . r = 1 / s`` the surface point is ``X_t = r / w``, and its homogeneous source
    pixel ``K_s R^T (X_t - t)`` is, times ``w``, ``q = A r - (A t) w`` with ``A = N K_s R^T`` (N maps
    pixels to the grid's [-1, 1]): a per-pixel constant minus a multiple of ``w``. ``grid = q_xy / q_z``,
    inside the source where ``|q_x|, |q_y| <= q_z``; the depth is ``r_z / w``.
    """
    K = torch.tensor([[[m.fx, 0.0, m.cx], [0.0, m.fy, m.cy], [0.0, 0.0, 1.0]] for m in src_models], dtype=R.dtype, device=R.device)
    A = _normalizer(size, R.dtype, R.device) @ K @ R.transpose(-1, -2)  # [B, 3, 3]
    base = A @ rays  # [B, 3, P]
    tau = A @ t[..., None]  # [B, 3, 1]
    if torch.is_grad_enabled() and g.requires_grad and not (base.requires_grad or tau.requires_grad):
        return _PinholeTexcoords.apply(g, index, rays, base, tau)
    return _pinhole_forward(g, index, rays, base, tau)[:3]


def _pinhole_forward(g, index, rays, base, tau):
    w = _inverse_distance(g, index, rays)  # 1 / s
    qx, qy, qz = (torch.addcmul(base[:, k], w, tau[:, k], value=-1.0) for k in range(3))
    ok = (torch.minimum(w, qz) > 0) & (torch.maximum(qx.abs(), qy.abs()) <= qz)
    grid = torch.where(ok[..., None], torch.stack([qx, qy], -1) / qz[..., None], torch.full((), -2.0, dtype=w.dtype, device=w.device))
    depth = torch.where(ok, rays[:, 2] / w, torch.zeros((), dtype=w.dtype, device=w.device))
    return grid, depth, ok, w, qz


class _PinholeTexcoords(torch.autograd.Function):
    """:func:`_pinhole_forward` with a fused backward to ``g`` only (pose and rays carry no gradient).

    ``d grid / d w = (grid tau_z - tau_xy) / q_z`` and ``d depth / d w = -depth / w``; the per-pixel
    gradient of ``g`` is ``(d L / d w) r``, summed per triangle.
    """

    @staticmethod
    def forward(ctx, g, index, rays, base, tau):
        grid, depth, ok, w, qz = _pinhole_forward(g, index, rays, base, tau)
        ctx.save_for_backward(index, rays, tau, grid, depth, ok, w, qz)
        ctx.rows = g.shape[1]
        ctx.mark_non_differentiable(ok)
        return grid, depth, ok

    @staticmethod
    def backward(ctx, grad_grid, grad_depth, _):
        index, rays, tau, grid, depth, ok, w, qz = ctx.saved_tensors
        B, P = index.shape
        gx, gy = grad_grid[..., 0], grad_grid[..., 1]
        dw = gx * torch.addcmul(-tau[:, 0], grid[..., 0], tau[:, 2])
        dw = torch.addcmul(dw, gy, torch.addcmul(-tau[:, 1], grid[..., 1], tau[:, 2])) / qz
        dw = torch.addcmul(dw, grad_depth, depth / w, value=-1.0)
        dw = torch.where(ok, dw, torch.zeros((), dtype=dw.dtype, device=dw.device))
        grad_g = torch.zeros(3, ctx.rows, dtype=dw.dtype, device=dw.device)
        grad_g.index_add_(1, index.reshape(-1), (dw[:, None] * rays).transpose(0, 1).reshape(3, B * P))
        return grad_g, None, None, None, None


def _model_texcoords(g, index, rays, src_models, R, t, size):
    """Texture coordinates through the source camera models' ``project`` (any model, autograd)."""
    Hs, Ws = size
    w = _inverse_distance(g, index, rays)
    s = 1.0 / torch.where(w > 0, w, torch.ones_like(w))  # ray parameter of the surface point
    point_s = (s[:, None] * rays - t[..., None]).transpose(1, 2) @ R  # R^T (X_t - t), as row vectors [B, P, 3]
    uv, src_in_view = _per_item("project", src_models, point_s)
    ok = (w > 0) & src_in_view & (uv[..., 0] >= -0.5) & (uv[..., 0] <= Ws - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= Hs - 0.5)
    norm = torch.stack([(uv[..., 0] + 0.5) / Ws * 2 - 1, (uv[..., 1] + 0.5) / Hs * 2 - 1], -1)
    grid = torch.where(ok[..., None], norm, torch.full_like(norm, -2.0))
    depth = torch.where(ok, s * rays[:, 2], torch.zeros_like(s))
    return grid, depth, ok
