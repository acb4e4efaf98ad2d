"""LSS pillar pooling: vrkit's sparse product against LSS's outer product + sort-and-cumsum, same input.

At the LSS paper's scale (41 depth bins, 8x22 features from 128x352 images, 64 channels,
200x200 grid at 0.5 m, batch 4), for one and six nuScenes cameras, forward and backward, from
the depth probabilities ``[B, N, D, h, w]`` and the context ``[B, N, C, h, w]`` the network
produces. Every method starts from those two tensors, so the outer product that LSS materialises
(``[B, N, D, h, w, C]``) is timed where a method needs it.

- ``reference``: LSS's published algorithm (outer product, quantise, drop points off the grid,
  argsort by a (x, y, z, batch) rank, cumulative sum with a custom backward, keep the last entry
  per rank, difference, scatter into the voxel grid), re-implemented from the description, not
  copied. It floors cells, as vrkit does.
- ``sparse`` (vrkit's default): a sparse ``[cells x pixels]`` matrix, structure cached per
  calibration, times the context; no outer product.
- ``segment``, ``index_add``: vrkit's older poolers of the outer product.

Outputs and both gradients are checked equal to the reference in float64 before timing in
float32. The official code truncates instead of flooring, which keeps the points up to one cell
before the grid's lower edges; the benchmark counts them, and checks vrkit's reference-LSS pooler
(``vrkit_lss.reference.ReferencePooler``, official frustum and truncation) against a truncating
cumsum reference on the official geometry.

Times are milliseconds per forward + backward, runs interleaved (so a load change hits every
method alike); the speed-up is the ratio of medians, with the range of the per-round ratios.
The traffic column is an estimate of the bytes each method must move (below, :func:`traffic`),
and the rate it implies is set beside this machine's copy bandwidth, measured here.

Run: ``.venv/bin/python benchmarks/bench_lss_pooling.py [--repeats 9]``
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from vrkit.data import BEVGrid
from vrkit.rig import preset
from vrkit_lss import FrustumPooler, depth_values, frustum_points
from vrkit_lss.reference import ReferencePooler, grid_state, reference_frustum, reference_geometry

BAR, GOAL = 5.0, 10.0  # issue 17: at least 5x at six cameras, batch 4; 10x the goal


class _QuickCumsum(torch.autograd.Function):
    """LSS's cumsum trick: per-rank sums of sorted rows, with a gather for the backward."""

    @staticmethod
    def forward(ctx, x, geom, ranks):
        x = x.cumsum(0)
        kept = torch.ones(x.shape[0], device=x.device, dtype=torch.bool)
        kept[:-1] = ranks[1:] != ranks[:-1]
        x, geom = x[kept], geom[kept]
        x = torch.cat((x[:1], x[1:] - x[:-1]))
        back = torch.cumsum(kept, 0) - kept.long()  # group of each row: kept rows strictly before it
        ctx.save_for_backward(back)
        ctx.mark_non_differentiable(geom)
        return x, geom

    @staticmethod
    def backward(ctx, grad_x, grad_geom):
        (back,) = ctx.saved_tensors
        return grad_x[back], None, None


def quantise(geometry: torch.Tensor, lower: torch.Tensor, step: torch.Tensor, truncate: bool) -> torch.Tensor:
    """Cells of ``geometry [..., 3]``: floored (vrkit) or truncated toward zero (the official ``.long()``)."""
    g = (geometry - lower) / step
    return (g if truncate else torch.floor(g)).long().reshape(-1, 3)


def reference_pool(depth: torch.Tensor, context: torch.Tensor, geometry: torch.Tensor, grid: BEVGrid, z_range: tuple[float, float],
                   truncate: bool = False) -> torch.Tensor:
    """LSS-style voxel pooling of ``depth x context``: ``[B, N, D, h, w]``, ``[B, N, C, h, w]`` -> ``[B, C, X, Y]``."""
    features = depth.unsqueeze(-1) * context.permute(0, 1, 3, 4, 2).unsqueeze(2)  # the outer product LSS forms
    b, n, d, h, w, c = features.shape
    _, nx, ny = grid.shape
    nz = 1
    x = features.reshape(-1, c)
    dx, bx, _ = grid_state(grid, z_range)
    lower, step = (bx - dx / 2.0).to(geometry.dtype), dx.to(geometry.dtype)
    g = quantise(geometry, lower, step, truncate)
    batch_ix = torch.arange(b, device=x.device).repeat_interleave(n * d * h * w)
    g = torch.cat([g, batch_ix[:, None]], 1)
    kept = (g[:, 0] >= 0) & (g[:, 0] < nx) & (g[:, 1] >= 0) & (g[:, 1] < ny) & (g[:, 2] >= 0) & (g[:, 2] < nz)
    x, g = x[kept], g[kept]
    ranks = g[:, 0] * (ny * nz * b) + g[:, 1] * (nz * b) + g[:, 2] * b + g[:, 3]
    order = ranks.argsort()
    x, g, ranks = x[order], g[order], ranks[order]
    x, g = _QuickCumsum.apply(x, g, ranks)
    out = torch.zeros((b, c, nz, nx, ny), device=x.device, dtype=x.dtype)
    out[g[:, 3], :, g[:, 2], g[:, 0], g[:, 1]] = x
    return torch.cat(out.unbind(2), 1)


def points_kept(geometry: torch.Tensor, grid: BEVGrid, z_range: tuple[float, float], truncate: bool) -> int:
    dx, bx, nx = grid_state(grid, z_range)
    g = quantise(geometry, (bx - dx / 2.0).to(geometry.dtype), dx.to(geometry.dtype), truncate)
    return int(((g >= 0) & (g < nx)).all(-1).sum())


def lss_cameras(name: str, batch: int, dtype: torch.dtype):
    """nuScenes cameras as LSS feeds them: 1600x900 resized to 352x198, the top 70 rows cropped."""
    rig = preset(name).resized(352, 198)
    cams = [c.cropped(0, 70, 352, 128) for c in rig.cameras]
    K = torch.stack([torch.from_numpy(c.intrinsics) for c in cams]).to(dtype)
    E = torch.stack([torch.from_numpy(c.sensor_to_ego.copy()) for c in cams]).to(dtype)
    return K.expand(batch, -1, -1, -1).contiguous(), E.expand(batch, -1, -1, -1).contiguous()


def traffic(method: str, b: int, points: int, on_grid: int, entries: int, occupied: int, pixels: int, cells: int, c: int, bins: int) -> float:
    """Estimated bytes a forward + backward must move (float32 values, int64 indices).

    Counted once per pass over each tensor an operation reads or writes: the dense BEV output and
    its gradient (``b * cells * c``), for the outer-product methods the ``[points, C]`` product
    (formed, read by the pooling, its gradient written and read by the product's backward) and
    its on-grid rows, for ``sparse`` the gathered context and per-cell rows of its three products.
    Caches make the real figure lower where rows are re-read; this is the order of magnitude.
    """
    f, i = 4, 8
    common = 3 * b * cells * c * f  # zero and write the output, read its gradient
    common += 2 * pixels * c * f + 2 * pixels * bins * f  # context and depth in, their gradients out
    if method == "sparse":
        products = 3 * entries * c * f  # context rows gathered by A @ context and the depth gradient's dot products, gradient rows by A^T @ grad
        return common + products + 4 * occupied * c * f + 4 * entries * (i + f) + 4 * on_grid * (i + f)
    product = 4 * points * c * f  # the outer product formed, read, its gradient written and read
    rows = 4 * on_grid * c * f  # the on-grid rows gathered and summed, and their gradient
    return common + product + rows + 4 * on_grid * i


def copy_bandwidth() -> float:
    """Bytes per second of a large in-memory copy (read + write), the best of three."""
    src = torch.empty(64 * 2**20 // 4)
    src.fill_(1.0)
    dst = torch.empty_like(src)
    best = min(_timed(lambda: dst.copy_(src)) for _ in range(5))
    return 2 * src.numel() * 4 / best


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def interleaved(fns: dict, repeats: int) -> dict[str, list[float]]:
    """Milliseconds per round per function, functions interleaved within each round."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            times[name].append(_timed(fn) * 1000)
    return times


def check_equal(methods: dict, depth64, context64, grad64, against: str) -> None:
    results = {}
    for name, f in methods.items():
        d, c = depth64.clone().requires_grad_(True), context64.clone().requires_grad_(True)
        out = f(d, c)
        out.backward(grad64)
        results[name] = (out.detach(), d.grad, c.grad)
    for name, got in results.items():
        for what, a, b in zip(("output", "depth gradient", "context gradient"), got, results[against]):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=lambda m: f"{name} {what} differs from {against}: {m}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    grid = BEVGrid(x=(-50.0, 50.0), y=(-50.0, 50.0), resolution=0.5)
    depths, stride, z_range, batch, channels, size = depth_values(4.0, 45.0, 1.0), 16, (-10.0, 10.0), 4, 64, (352, 128)
    h, w, bins = 8, 22, len(depths)
    bandwidth = copy_bandwidth() if dev.type == "cpu" else float("nan")
    print(f"device {dev}, threads {torch.get_num_threads()}, grid {grid.shape[1]}x{grid.shape[2]}, D={bins}, {h}x{w} features, "
          f"C={channels}, batch {batch}; forward + backward from depth and context; copy bandwidth {bandwidth / 1e9:.1f} GB/s")
    print(f"ms per run: min / median / max of {args.repeats}, interleaved; speed-up = reference median / method median [range of per-round ratios]")
    verdicts = []
    for rig_name in ("nuscenes_front", "nuscenes_6cam"):
        K, E = lss_cameras(rig_name, batch, torch.float64)
        n = K.shape[1]
        geometry = frustum_points(K, E, size, stride, depths).to(dev)
        K, E = K.to(dev), E.to(dev)
        gen = torch.Generator().manual_seed(0)
        depth64 = torch.rand(batch, n, bins, h, w, generator=gen, dtype=torch.float64).to(dev)
        context64 = torch.rand(batch, n, channels, h, w, generator=gen, dtype=torch.float64).to(dev)
        grad64 = torch.rand(batch, channels, *grid.shape[1:], generator=gen, dtype=torch.float64).to(dev)
        poolers = {m: FrustumPooler(grid, depths, stride, z_range, method=m) for m in ("sparse", "segment", "index_add")}
        methods = {"reference": lambda d, c, g=geometry: reference_pool(d, c, g, grid, z_range)}
        methods.update({m: (lambda p: lambda d, c: p.pool(d, c, K, E, size))(p) for m, p in poolers.items()})
        check_equal(methods, depth64, context64, grad64, against="reference")

        # The official rounding, on the official geometry: vrkit's ReferencePooler against a truncating cumsum.
        official = reference_geometry(reference_frustum(size, stride, depths), K[0].cpu(), E[0].cpu()).to(dev)
        official = official.expand(batch, *official.shape)
        check_equal({"truncating reference": lambda d, c: reference_pool(d, c, official, grid, z_range, truncate=True),
                     "ReferencePooler": lambda d, c: ReferencePooler(grid, depths, stride, z_range).pool(d, c, K, E, size)},
                    depth64, context64, grad64, against="truncating reference")
        floor_kept, trunc_kept = (points_kept(official.float(), grid, z_range, t) for t in (False, True))

        # Timing in float32; the one-off plan build (per calibration) is timed on its own.
        depth, context = depth64.float().requires_grad_(True), context64.float().requires_grad_(True)
        grad, geom32, K32, E32 = grad64.float(), geometry.float(), K.float(), E.float()
        methods["reference"] = lambda d, c: reference_pool(d, c, geom32, grid, z_range)
        methods.update({m: (lambda p: lambda d, c: p.pool(d, c, K32, E32, size))(p) for m, p in poolers.items()})
        for p in poolers.values():
            p.clear()
        build = _timed(lambda: (poolers["sparse"].sparse_plan(K32, E32, size, (h, w)), sync())) * 1000
        plan = poolers["sparse"].sparse_plan(K32, E32, size, (h, w))

        def runner(f):
            def run():
                depth.grad = context.grad = None
                f(depth, context).backward(grad)
                sync()
            return run

        fns = {name: runner(f) for name, f in methods.items()}
        for fn in fns.values():
            fn()  # warm-up
        ms = interleaved(fns, args.repeats)
        points = batch * n * bins * h * w
        sizes = dict(b=batch, points=points, on_grid=len(plan.depth_index), entries=len(plan.col), occupied=plan.occupied,
                     pixels=batch * n * h * w, cells=grid.shape[1] * grid.shape[2], c=channels, bins=bins)
        ref_median = statistics.median(ms["reference"])
        print(f"\n{n} camera(s): {points} frustum points, {sizes['on_grid']} on the grid; sparse plan {sizes['entries']} entries "
              f"in {sizes['occupied']} cells, built in {build:.1f} ms once per calibration")
        print(f"  truncating instead of flooring keeps {trunc_kept - floor_kept} more points ({100 * (trunc_kept / floor_kept - 1):.1f}%) "
              "on the official geometry; both roundings checked equal to their cumsum reference (float64, 1e-9)")
        print(f"  {'method':<10} {'ms min / median / max':>24} {'speed-up':>20} {'traffic':>9} {'rate':>10}")
        for name, t in ms.items():
            med = statistics.median(t)
            ratios = sorted(r / m for r, m in zip(ms["reference"], t))
            mb = traffic("sparse" if name == "sparse" else "product", **sizes)
            up = f"{ref_median / med:5.1f}x [{ratios[0]:.1f}-{ratios[-1]:.1f}]" if name != "reference" else ""
            rate = mb / (med / 1000)
            print(f"  {name:<10} {min(t):7.1f} / {med:6.1f} / {max(t):6.1f} {up:>20} {mb / 1e6:7.0f}MB {rate / 1e9:6.1f}GB/s"
                  + (f" ({100 * rate / bandwidth:.0f}% of copy)" if bandwidth == bandwidth else ""))
        if n == 6:
            speedup = ref_median / statistics.median(ms["sparse"])
            verdicts.append(f"B{batch}N6 sparse {speedup:.1f}x the reference: bar {BAR:.0f}x {'met' if speedup >= BAR else 'NOT met'}, "
                            f"goal {GOAL:.0f}x {'met' if speedup >= GOAL else 'not met'}")
    print()
    print("\n".join(verdicts))


if __name__ == "__main__":
    main()
