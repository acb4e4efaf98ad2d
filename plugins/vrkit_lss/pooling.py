"""Lift-splat pooling with a frustum-to-cell index cached per calibration.

LSS lifts every feature-map pixel to ``D`` depth hypotheses, maps those points into the ego frame
and sums, per BEV pillar, the features of the points that fall into it. The feature of point
``(n, d, q)`` is the outer product ``depth[n, d, q] * context[n, q, :]``. Which point lands in which
pillar depends only on the calibration, the image size and the grid, never on the image content,
so :class:`FrustumPooler` computes that assignment once per calibration (a batch's plan is cached
too) and pools every batch without any sort.

The default method, ``"sparse"``, never forms the ``[B, N, D, h, w, C]`` outer product. The pooled
BEV is a sparse matrix times the context: ``bev[cell] = sum_q A[cell, q] * context[q]`` with
``A[cell, q] = sum of depth[d, q] over the bins d of pixel q that land in the cell``. The matrix's
structure (CSR over the occupied cells, and its transpose for the backward) is part of the cached
plan; only its values, ``depth`` gathered, change per batch. The backward is the transposed product
for the context and a sampled dense-dense product for the depth. This is BEVPool v2's idea (Huang
& Huang 2022: precompute the depth-bin and feature index of every frustum point and multiply on the
fly) in plain torch: feature traffic falls by about ``D``, and it runs wherever torch's sparse CSR
products do (CPU through MKL, CUDA through cuSPARSE). ``"segment"`` (gather + ``segment_reduce``
of the outer product) and ``"index_add"`` (one ``index_add_``, :func:`splat`) pool the outer
product; they are kept as plain references (``benchmarks/bench_lss_pooling.py`` times all three).

Depth bins coarser than the grid alias: a forward-looking camera puts every point of depth ``d``
at ego ``x = t_x + d``, so 1 m bins on 0.5 m cells fill only every second row of cells, in a
phase set by the camera's position, and a camera moved by an odd number of cells presents the
BEV encoder with the other phase. ``spread`` (the compact LSS's ``depth_spread`` option; its
default anti-aliased BEV encoder already copes with the gaps) splats each depth bin as a box over
its whole interval ``[d - step / 2, d + step / 2)``:
``spread`` evenly spaced sub-points each get ``1 / spread`` of the feature. The assignment stays
a cached index; with ``"sparse"`` sub-points of one pixel in one cell merge into one matrix entry.
"""

from __future__ import annotations

from collections import OrderedDict
import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import warnings

import torch

from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError

__all__ = ["depth_values", "frustum_points", "cell_assignment", "splat", "PoolingPlan", "pillar_sum", "SparsePlan", "sparse_splat",
           "FrustumPooler", "POOLING_METHODS"]

POOLING_METHODS = ("sparse", "segment", "index_add")


def depth_values(d_min: float, d_max: float, step: float) -> torch.Tensor:
    """The depth hypotheses ``d_k = d_min + k * step`` for ``k < (d_max - d_min) / step``, ``[D]`` float64.

    Example:
        >>> depth_values(4.0, 45.0, 1.0).shape   # LSS's 41 bins, 4 ... 44 m
        torch.Size([41])
    """
    n = int(round((d_max - d_min) / step))
    return d_min + step * torch.arange(n, dtype=torch.float64)


def frustum_points(
    intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int], stride: int, depths: torch.Tensor
) -> torch.Tensor:
    """Ego-frame points of every (depth, feature pixel) of every camera.

    Args:
        intrinsics: ``[..., 3, 3]`` pinhole matrices of the input images (any invertible 3x3, so
            resizes, crops and in-plane rotations folded into them are honoured).
        extrinsics: ``[..., 4, 4]`` ``sensor_to_ego``.
        image_size: ``(W, H)`` of the input images.
        stride: the feature map's downsampling factor; ``W`` and ``H`` are multiples of it.
        depths: ``[D]`` depths along the optical axis (metres).

    Returns:
        ``[..., D, H / stride, W / stride, 3]`` points in the ego frame, in ``intrinsics``' dtype.

    Convention:
        Pixel centres are at integer coordinates (OpenCV). Feature cell ``(r, c)`` covers pixels
        ``[c * stride, (c + 1) * stride)`` and stands for the pixel at its centre,
        ``u = c * stride + (stride - 1) / 2`` (likewise ``v``). A point at depth ``d`` is
        ``E @ (d * K^-1 [u, v, 1])``: ``d`` is the camera-frame z, as in LSS.
    """
    w, h = image_size[0] // stride, image_size[1] // stride
    dev, dt = intrinsics.device, intrinsics.dtype
    u = torch.arange(w, device=dev, dtype=dt) * stride + (stride - 1) / 2
    v = torch.arange(h, device=dev, dtype=dt) * stride + (stride - 1) / 2
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], -1)  # [h, w, 3]
    rays = torch.einsum("...ij,hwj->...hwi", torch.linalg.inv(intrinsics), pix)  # [..., h, w, 3]
    d = depths.to(device=dev, dtype=dt)
    cam = rays[..., None, :, :, :] * d[:, None, None, None]  # [..., D, h, w, 3]
    R, t = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    return torch.einsum("...ij,...dhwj->...dhwi", R, cam) + t[..., None, None, None, :]


def cell_assignment(points: torch.Tensor, grid: BEVGrid, z_range: tuple[float, float]) -> tuple[torch.Tensor, torch.Tensor]:
    """Which points fall on the grid, and into which cell.

    Args:
        points: ``[P, 3]`` ego-frame points.
        grid: the BEV grid; cells follow its ``[X, Y]`` convention.
        z_range: ``(z_min, z_max)``: points outside this height band are dropped (LSS: -10, 10).

    Returns:
        ``(point_index [K], cell_index [K])``, long: point ``point_index[k]`` lies in flat cell
        ``cell_index[k] = i * Y + j``. Sorted by cell, which keeps the scatter's writes local.
    """
    _, _, ny = grid.shape
    i, j, inside = grid.cell_index(points[:, :2])
    inside &= (points[:, 2] >= z_range[0]) & (points[:, 2] < z_range[1])
    point_index = torch.nonzero(inside).reshape(-1)
    cell = (i * ny + j)[point_index]
    order = torch.argsort(cell, stable=True)
    return point_index[order], cell[order]


def splat(features: torch.Tensor, point_index: torch.Tensor, cell_index: torch.Tensor, num_cells: int) -> torch.Tensor:
    """Sum the rows ``features[point_index]`` into cells ``cell_index``: ``[P, C] -> [num_cells, C]``.

    One gather and one ``index_add_``: differentiable with respect to ``features``, any device.
    """
    out = features.new_zeros(num_cells, features.shape[-1])
    return out.index_add_(0, cell_index, features.index_select(0, point_index))


@dataclass(frozen=True)
class PoolingPlan:
    """A batch's frustum-to-cell assignment, sorted by cell, ready for :func:`pillar_sum`.

    Attributes:
        point_index: ``[K]`` rows of the flattened ``[B * P, C]`` features that land on the grid,
            sorted by (sample, cell).
        counts: ``[U]`` how many of them fall in each occupied cell.
        segment_of_point: ``[K]`` the occupied cell (0 .. U-1) of each of them.
        cell_batch, cell_index: ``[U]`` sample and flat cell ``i * Y + j`` of each occupied cell.
        rows, batch, cells: ``B * P``, ``B`` and ``X * Y``.
        unique_rows: whether every row appears at most once in ``point_index`` (``spread`` 1);
            otherwise the backward accumulates instead of copying.
    """

    point_index: torch.Tensor
    counts: torch.Tensor
    segment_of_point: torch.Tensor
    cell_batch: torch.Tensor
    cell_index: torch.Tensor
    rows: int
    batch: int
    cells: int
    unique_rows: bool = True

    @classmethod
    def build(cls, point_index: torch.Tensor, batch_cell: torch.Tensor, rows: int, batch: int, cells: int, unique_rows: bool = True) -> "PoolingPlan":
        """From rows and their flat ``sample * cells + cell`` indices, sorted by the latter."""
        occupied, counts = torch.unique_consecutive(batch_cell, return_counts=True)
        segment = torch.repeat_interleave(torch.arange(len(occupied), device=counts.device), counts)
        return cls(point_index, counts, segment, occupied // cells, occupied % cells, rows, batch, cells, unique_rows)


class _PillarSum(torch.autograd.Function):
    """Sum of feature rows per occupied cell, written into a dense ``[B, C, X * Y]`` tensor."""

    @staticmethod
    def forward(ctx, features: torch.Tensor, plan: PoolingPlan) -> torch.Tensor:
        out = features.new_zeros(plan.batch, features.shape[1], plan.cells)
        if plan.counts.numel():  # otherwise no point is on the grid and the sums stay zero
            rows = features.index_select(0, plan.point_index)  # sorted by cell
            sums = torch.segment_reduce(rows, "sum", lengths=plan.counts, axis=0)  # [U, C]
            out[plan.cell_batch, :, plan.cell_index] = sums
        ctx.plan = plan
        ctx.shape = features.shape
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        plan = ctx.plan
        out = grad.new_zeros(ctx.shape)
        if plan.counts.numel():
            per_cell = grad[plan.cell_batch, :, plan.cell_index]  # [U, C]
            per_point = per_cell.index_select(0, plan.segment_of_point)  # [K, C]
            if plan.unique_rows:
                out.index_copy_(0, plan.point_index, per_point)  # rows are unique: a copy, not an add
            else:
                out.index_add_(0, plan.point_index, per_point)  # a spread row feeds several cells
        return out, None


def pillar_sum(features: torch.Tensor, plan: PoolingPlan) -> torch.Tensor:
    """Sum feature rows ``[B * P, C]`` into their cells: ``[B, C, X * Y]`` (differentiable, any device)."""
    return _PillarSum.apply(features, plan)


@dataclass(frozen=True)
class SparsePlan:
    """A batch's frustum as the structure of a sparse ``[occupied cells x pixels]`` matrix.

    Pixels are the rows of the flattened context ``[B * N * h * w, C]``; depth points are the
    entries of the flattened depth ``[B * N * D * h * w]``. Entry ``(u, q)`` of the matrix is the
    sum of the depth values of pixel ``q``'s points in occupied cell ``u``.

    Attributes:
        depth_index: ``[K]`` the depth points that land on the grid.
        entry_of_point: ``[K]`` the matrix entry each of them adds to (entries are in CSR order).
        crow, col: ``[U + 1]``, ``[E]`` the CSR structure (rows: occupied cells; columns: pixels).
        t_order, t_crow, t_col: the transpose's CSR structure: entry ``t_order[e]`` is its ``e``-th.
        cell_batch, cell_index: ``[U]`` sample and flat cell ``i * Y + j`` of each occupied cell.
        pixels, batch, cells: ``B * N * h * w``, ``B`` and ``X * Y``.
        unique_points: whether each depth point lands once (``spread`` 1), so the backward copies.
    """

    depth_index: torch.Tensor
    entry_of_point: torch.Tensor
    crow: torch.Tensor
    col: torch.Tensor
    t_order: torch.Tensor
    t_crow: torch.Tensor
    t_col: torch.Tensor
    cell_batch: torch.Tensor
    cell_index: torch.Tensor
    pixels: int
    batch: int
    cells: int
    unique_points: bool = True

    @classmethod
    def build(cls, depth_index: torch.Tensor, batch_cell: torch.Tensor, bins: int, pixels_per_camera: int, pixels: int, batch: int, cells: int,
              unique_points: bool = True) -> "SparsePlan":
        """From depth points and their flat ``sample * cells + cell`` indices.

        ``depth_index`` indexes ``[B * N * D * h * w]``, so its pixel is
        ``(depth_index // (D * hw)) * hw + depth_index % hw`` with ``hw = pixels_per_camera``.
        """
        hw = pixels_per_camera
        pixel = torch.div(depth_index, bins * hw, rounding_mode="floor") * hw + depth_index % hw
        entry_key, entry_of_point = torch.unique(batch_cell * pixels + pixel, return_inverse=True)  # sorted: CSR order
        occupied, row = torch.unique_consecutive(torch.div(entry_key, pixels, rounding_mode="floor"), return_inverse=True)
        col = entry_key % pixels
        t_order = torch.argsort(col, stable=True)
        return cls(depth_index, entry_of_point, _offsets(row, len(occupied)), col, t_order, _offsets(col, pixels), row[t_order],
                   occupied // cells, occupied % cells, pixels, batch, cells, unique_points)

    @property
    def occupied(self) -> int:
        return len(self.cell_index)

    def to(self, device: torch.device | str) -> "SparsePlan":
        """The plan with its index tensors on ``device``."""
        return dataclasses.replace(self, **{f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(self)
                                            if isinstance(getattr(self, f.name), torch.Tensor)})

    @classmethod
    def concat(cls, plans: "list[SparsePlan]", points_per_sample: int) -> "SparsePlan":
        """The plan of a batch from its samples' one-sample plans, in order.

        A batch's occupied cells are sorted by (sample, cell) and its pixels by (sample, pixel),
        so each sample's CSR blocks follow the previous sample's: shifting the indices is all it
        takes, far cheaper than sorting the batch's entries again.
        """
        if len(plans) == 1:
            return plans[0]
        entries = _starts([len(p.col) for p in plans])
        occupied = _starts([p.occupied for p in plans])
        pixels = _starts([p.pixels for p in plans])
        total = plans[0].crow.new_tensor([int(entries[-1])])
        shift = lambda name, offsets: torch.cat([getattr(p, name) + int(o) for p, o in zip(plans, offsets)])
        rows = lambda name, offsets: torch.cat([*(getattr(p, name)[:-1] + int(o) for p, o in zip(plans, offsets)), total])
        return cls(
            depth_index=shift("depth_index", [b * points_per_sample for b in range(len(plans))]),
            entry_of_point=shift("entry_of_point", entries), crow=rows("crow", entries), col=shift("col", pixels),
            t_order=shift("t_order", entries), t_crow=rows("t_crow", entries), t_col=shift("t_col", occupied),
            cell_batch=torch.cat([torch.full_like(p.cell_index, b) for b, p in enumerate(plans)]),
            cell_index=torch.cat([p.cell_index for p in plans]),
            pixels=int(pixels[-1]), batch=len(plans), cells=plans[0].cells, unique_points=all(p.unique_points for p in plans))


def _starts(sizes: list[int]) -> list[int]:
    """Offsets of consecutive blocks of ``sizes``, and the total last: ``[0, s0, s0 + s1, ...]``."""
    out = [0]
    for n in sizes:
        out.append(out[-1] + n)
    return out


def _offsets(sorted_rows: torch.Tensor, n: int) -> torch.Tensor:
    """CSR row offsets ``[n + 1]`` of entries whose rows are ``sorted_rows``."""
    crow = sorted_rows.new_zeros(n + 1)
    crow[1:] = torch.bincount(sorted_rows, minlength=n).cumsum(0)
    return crow


def _csr(crow: torch.Tensor, col: torch.Tensor, values: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    with warnings.catch_warnings():  # torch calls its CSR support beta, once per process; the products used here are stable
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, values, shape, check_invariants=False)


class _SparseSplat(torch.autograd.Function):
    """``bev = A(depth) @ context`` per occupied cell, written into a dense ``[B, C, X * Y]``."""

    @staticmethod
    def forward(ctx, depth: torch.Tensor, context: torch.Tensor, plan: SparsePlan, scale: float) -> torch.Tensor:
        out = context.new_zeros(plan.batch, context.shape[1], plan.cells)
        values = depth.new_zeros(len(plan.col)).index_add_(0, plan.entry_of_point, depth.index_select(0, plan.depth_index))
        if scale != 1.0:
            values *= scale
        if plan.occupied:  # otherwise no point is on the grid and the sums stay zero
            out[plan.cell_batch, :, plan.cell_index] = _csr(plan.crow, plan.col, values, (plan.occupied, plan.pixels)) @ context
        ctx.save_for_backward(values, context)
        ctx.plan, ctx.scale, ctx.depth_size = plan, scale, depth.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        values, context = ctx.saved_tensors
        plan = ctx.plan
        grad_depth = grad_context = None
        per_cell = grad[plan.cell_batch, :, plan.cell_index] if plan.occupied else None  # [U, C]
        if ctx.needs_input_grad[0]:
            grad_depth = grad.new_zeros(ctx.depth_size)
            if plan.occupied:
                # d bev[u] / d depth[p] = scale * context[q(p)]: one dot product per matrix entry.
                pattern = _csr(plan.crow, plan.col, values, (plan.occupied, plan.pixels))
                per_entry = torch.sparse.sampled_addmm(pattern, per_cell, context.T, beta=0.0).values()
                per_point = per_entry.index_select(0, plan.entry_of_point) * ctx.scale
                if plan.unique_points:
                    grad_depth.index_copy_(0, plan.depth_index, per_point)
                else:
                    grad_depth.index_add_(0, plan.depth_index, per_point)  # a spread bin feeds several entries
        if ctx.needs_input_grad[1]:
            grad_context = grad.new_zeros(context.shape)
            if plan.occupied:
                grad_context = _csr(plan.t_crow, plan.t_col, values.index_select(0, plan.t_order), (plan.pixels, plan.occupied)) @ per_cell
        return grad_depth, grad_context, None, None


def sparse_splat(depth: torch.Tensor, context: torch.Tensor, plan: SparsePlan, scale: float = 1.0) -> torch.Tensor:
    """``scale * sum over points of depth x context`` per cell, without the outer product.

    Args:
        depth: ``[B * N * D * h * w]`` depth probabilities, flattened.
        context: ``[B * N * h * w, C]`` per-pixel features.
        plan: the batch's :class:`SparsePlan`.

    Returns:
        ``[B, C, X * Y]``, differentiable with respect to both inputs. Half-precision inputs are
        pooled in float32 (sparse products are not defined for them everywhere) and cast back.
    """
    dtype = torch.promote_types(depth.dtype, context.dtype)
    work = torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype
    with torch.autocast(depth.device.type, enabled=False):  # autocast would cast the sparse products back to half
        out = _SparseSplat.apply(depth.to(work), context.to(work).contiguous(), plan, float(scale))
    return out.to(dtype)


class FrustumPooler:
    """Pools frustum features into BEV cells, caching the assignment per calibration.

    Args:
        grid: the BEV grid.
        depths: ``[D]`` depth hypotheses (metres).
        stride: feature-map stride.
        z_range: the height band kept (metres).
        cache_size: calibrations remembered (least recently used are forgotten): a fixed rig
            needs one or two (flipped), a multi-rig set one per rig; randomly augmented
            extrinsics never repeat, so a large cache would only hold memory.
        method: ``"sparse"`` (default: a sparse matrix product, no outer product),
            ``"segment"`` (gather + segment sum of the outer product) or ``"index_add"`` (one
            ``index_add_`` of it); all give the same sums (module docstring).
        spread: sub-points per depth bin (default 1: each bin is one point at its depth). With
            ``spread = m`` bin ``d`` is splatted at ``d + step * ((s + 0.5) / m - 0.5)``,
            ``s < m``, each sub-point carrying ``1 / m`` of the feature: a box filter over the
            bin, the anti-aliasing needed when ``step`` exceeds the cell size (module docstring).
        step: the bin width for ``spread`` (default: the spacing of ``depths``).

    Shapes (:meth:`pool`, the model's call):
        - depth ``[B, N, D, h, w]``, context ``[B, N, C, h, w]``
        - intrinsics ``[B, N, 3, 3]``, extrinsics ``[B, N, 4, 4]``
        - returns ``[B, C, X, Y]``

    Calling the pooler on ready-made point features ``[B, N, D, h, w, C]`` (any feature, not only
    an outer product) pools them with ``"segment"`` or ``"index_add"``.

    The cache key of a sample is the bytes of its intrinsics and extrinsics plus the image size,
    so a rig seen again (every batch of a fixed rig) costs one dictionary look-up. Geometry is
    computed in float64 on the CPU: it is tiny next to the features, and exact cell boundaries
    must not depend on the features' precision or device.
    """

    def __init__(self, grid: BEVGrid, depths: torch.Tensor, stride: int, z_range: tuple[float, float] = (-10.0, 10.0), cache_size: int = 64,
                 method: str = "sparse", spread: int = 1, step: float | None = None):
        if method not in POOLING_METHODS:
            raise ConfigError(f"pooling method must be one of {', '.join(POOLING_METHODS)}, got {method!r}", key="model.pooling")
        if int(spread) != spread or spread < 1:
            raise ConfigError(f"spread must be a positive integer, got {spread!r}", key="model.options.spread")
        self.grid, self.stride, self.z_range = grid, int(stride), (float(z_range[0]), float(z_range[1]))
        self.depths = depths.to(torch.float64)
        self.spread = int(spread)
        if step is None:
            step = float(self.depths[1] - self.depths[0]) if len(self.depths) > 1 else 0.0
        self.step = float(step)
        self.cache_size, self.method = cache_size, method
        self._cache: OrderedDict[tuple, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
        self._sample_plans: OrderedDict[tuple, SparsePlan] = OrderedDict()
        self._plans: OrderedDict[tuple, PoolingPlan | SparsePlan] = OrderedDict()
        self.hits = self.misses = 0

    def clear(self) -> None:
        """Forget every cached assignment."""
        self._cache.clear()
        self._sample_plans.clear()
        self._plans.clear()

    def sample_index(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int], device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """``(point_index, cell_index)`` for one sample's cameras (``[N, 3, 3]``, ``[N, 4, 4]``)."""
        def build() -> tuple[torch.Tensor, torch.Tensor]:
            point_index, cell_index = self.assign(intrinsics.detach().cpu(), extrinsics.detach().cpu(), image_size)
            return point_index.to(device), cell_index.to(device)
        value, hit = _lru(self._cache, self._sample_key(intrinsics, extrinsics, image_size, device), self.cache_size, build)
        self._count(hit)
        return value

    def assign(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(point_index, cell_index)`` of one sample's frustum points (CPU tensors in, CPU out).

        vrkit's convention: pixel-centred feature cells, float64 geometry, floored cells. A
        subclass replaces this to reproduce another code's geometry (see ``vrkit_lss.reference``).
        """
        K, E = intrinsics.to(torch.float64), extrinsics.to(torch.float64)
        m = self.spread
        if m == 1:
            points = frustum_points(K, E, image_size, self.stride, self.depths).reshape(-1, 3)
            return cell_assignment(points, self.grid, self.z_range)
        offsets = self.step * ((torch.arange(m, dtype=torch.float64) + 0.5) / m - 0.5)
        sub = (self.depths[:, None] + offsets).reshape(-1)  # [D * m], bin-major
        points = frustum_points(K, E, image_size, self.stride, sub)  # [N, D * m, h, w, 3]
        hw = points.shape[-3] * points.shape[-2]
        sub_index, cell_index = cell_assignment(points.reshape(-1, 3), self.grid, self.z_range)
        # sub-point ((n * D + k) * m + s) * hw + q is a copy of feature row (n * D + k) * hw + q
        return torch.div(sub_index, m * hw, rounding_mode="floor") * hw + sub_index % hw, cell_index

    @staticmethod
    def _sample_key(intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int], device: torch.device) -> tuple:
        """One sample's calibration as a cache key: the bytes of its float64 matrices, size and device."""
        K = intrinsics.detach().to("cpu", torch.float64)
        E = extrinsics.detach().to("cpu", torch.float64)
        return (K.numpy().tobytes(), E.numpy().tobytes(), tuple(image_size), str(device))

    def _count(self, hit: bool, samples: int = 1) -> None:
        if hit:
            self.hits += samples
        else:
            self.misses += samples

    def plan(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int], points_per_sample: int) -> PoolingPlan:
        """The :class:`PoolingPlan` of a batch (cached per batch of calibrations)."""
        def build(keys: list[tuple]) -> PoolingPlan:
            src, dst = self.batch_index(intrinsics, extrinsics, image_size, points_per_sample)
            return PoolingPlan.build(src, dst, intrinsics.shape[0] * points_per_sample, intrinsics.shape[0], self._cells, unique_rows=self.spread == 1)
        return self._batch_plan("segment", intrinsics, extrinsics, image_size, build)

    def sparse_plan(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int], feature_size: tuple[int, int]) -> SparsePlan:
        """The :class:`SparsePlan` of a batch whose feature maps are ``feature_size = (h, w)``.

        Built from one plan per calibration (cached like the assignment), so a batch of known
        calibrations in a new order (random flips, shuffled rigs) costs a concatenation."""
        n = intrinsics.shape[1]
        hw = feature_size[0] * feature_size[1]

        def sample_plan(i: int, key: tuple) -> SparsePlan:
            def build() -> SparsePlan:
                # Straight from the geometry: the plan holds the assignment, which need not be cached twice.
                point_index, cell_index = self.assign(intrinsics[i].detach().cpu(), extrinsics[i].detach().cpu(), image_size)
                return SparsePlan.build(point_index, cell_index, len(self.depths), hw, n * hw, 1, self._cells,
                                        unique_points=self.spread == 1).to(intrinsics.device)
            plan, hit = _lru(self._sample_plans, (hw, *key), self.cache_size, build)
            self._count(hit)
            return plan

        def build(keys: list[tuple]) -> SparsePlan:
            return SparsePlan.concat([sample_plan(i, key) for i, key in enumerate(keys)], n * len(self.depths) * hw)
        return self._batch_plan("sparse", intrinsics, extrinsics, image_size, build)

    @property
    def _cells(self) -> int:
        return self.grid.shape[1] * self.grid.shape[2]

    def _batch_plan(self, kind: str, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int], build):
        """A batch's plan, cached by its samples' calibrations; ``build(sample keys)`` makes a missing one."""
        keys = [self._sample_key(intrinsics[b], extrinsics[b], image_size, intrinsics.device) for b in range(intrinsics.shape[0])]
        # Batch plans are large; a handful covers a fixed rig and its augmentations' repeats.
        plan, hit = _lru(self._plans, (kind, *keys), 8, lambda: build(keys))
        if hit:  # a miss is counted per sample, by the sample caches
            self._count(True, len(keys))
        return plan

    def batch_index(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int], points_per_sample: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Indices into the flattened batch: rows of ``[B * P, C]`` and cells of ``[B * X * Y]``."""
        src, dst = [], []
        for b in range(intrinsics.shape[0]):
            p, c = self.sample_index(intrinsics[b], extrinsics[b], image_size, intrinsics.device)
            src.append(p + b * points_per_sample)
            dst.append(c + b * self._cells)
        return torch.cat(src), torch.cat(dst)

    def pool(self, depth: torch.Tensor, context: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """Pool ``depth [B, N, D, h, w]`` x ``context [B, N, C, h, w]`` into ``[B, C, X, Y]``."""
        if self.method != "sparse":
            return self(depth.unsqueeze(-1) * context.permute(0, 1, 3, 4, 2).unsqueeze(2), intrinsics, extrinsics, image_size)
        b, n, d, h, w = depth.shape
        c = context.shape[2]
        _, nx, ny = self.grid.shape
        plan = self.sparse_plan(intrinsics, extrinsics, image_size, (h, w))
        pixels = context.permute(0, 1, 3, 4, 2).reshape(b * n * h * w, c)
        return sparse_splat(depth.reshape(-1), pixels, plan, 1.0 / self.spread).reshape(b, c, nx, ny)

    def __call__(self, features: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """Pool ready-made point features ``[B, N, D, h, w, C]`` into ``[B, C, X, Y]``."""
        b, n, d, h, w, c = features.shape
        _, nx, ny = self.grid.shape
        if self.method == "index_add":
            src, dst = self.batch_index(intrinsics, extrinsics, image_size, n * d * h * w)
            pooled = splat(features.reshape(-1, c), src, dst, b * nx * ny)
            pooled = pooled.reshape(b, nx, ny, c).permute(0, 3, 1, 2)
        else:  # "segment", and "sparse", whose matrix needs the factors: pooling given features is a segment sum
            plan = self.plan(intrinsics, extrinsics, image_size, n * d * h * w)
            pooled = pillar_sum(features.reshape(-1, c), plan).reshape(b, c, nx, ny)
        return pooled if self.spread == 1 else pooled * (1.0 / self.spread)


def _lru(cache: OrderedDict, key: tuple, limit: int, build: Callable[[], Any]) -> tuple[Any, bool]:
    """``(cache[key], True)``, refreshed as most recently used, or ``(build(), False)`` stored under
    ``key``, the least recently used entry forgotten beyond ``limit``."""
    value = cache.get(key)
    if value is not None:
        cache.move_to_end(key)
        return value, True
    value = cache[key] = build()
    if len(cache) > limit:
        cache.popitem(last=False)
    return value, False
