"""LSS pillar pooling: vrkit's cached index + index_add_ against LSS's sort-and-cumsum, same input.

At the LSS paper's scale (41 depth bins, 8x22 features from 128x352 images, 64 channels,
200x200 grid at 0.5 m, batch 4), for one and six nuScenes cameras, forward and backward.
The reference below re-implements LSS's published algorithm (quantise, drop points off the grid,
argsort by a (x, y, z, batch) rank, cumulative sum with a custom backward, keep the last entry per
rank, difference, scatter into the voxel grid); it is written from the description, not copied.
Both run in this process on the same features and geometry; outputs and gradients are checked
equal in float64 before timing in float32.

Run: ``.venv/bin/python benchmarks/bench_lss_pooling.py [--repeats 5]``
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from vrkit.data import BEVGrid
from vrkit.rig import preset
from vrkit_lss import FrustumPooler, depth_values, frustum_points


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


def reference_pool(features: torch.Tensor, geometry: torch.Tensor, grid: BEVGrid, z_range: tuple[float, float]) -> torch.Tensor:
    """LSS-style voxel pooling. features ``[B, N, D, h, w, C]``, geometry ``[B, N, D, h, w, 3]`` -> ``[B, C, X, Y]``."""
    b, n, d, h, w, c = features.shape
    _, nx, ny = grid.shape
    nz = 1
    x = features.reshape(-1, c)
    lower = torch.tensor([grid.x[0], grid.y[0], z_range[0]], device=x.device, dtype=geometry.dtype)
    step = torch.tensor([grid.resolution, grid.resolution, z_range[1] - z_range[0]], device=x.device, dtype=geometry.dtype)
    g = torch.floor((geometry - lower) / step).long().reshape(-1, 3)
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


def lss_cameras(name: str, batch: int, dtype: torch.dtype):
    """nuScenes cameras as LSS feeds them: 1600x900 resized to 352x198, the top 70 rows cropped."""
    rig = preset(name).resized(352, 198)
    cams = [c.cropped(0, 70, 352, 128) for c in rig.cameras]
    K = torch.stack([torch.from_numpy(c.intrinsics) for c in cams]).to(dtype)
    E = torch.stack([torch.from_numpy(c.sensor_to_ego.copy()) for c in cams]).to(dtype)
    return K.expand(batch, -1, -1, -1).contiguous(), E.expand(batch, -1, -1, -1).contiguous()


def interleaved(fns: dict, repeats: int) -> dict[str, tuple[float, float]]:
    """(min, median) milliseconds per function, runs interleaved so load changes hit all alike."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {k: (min(v) * 1000, statistics.median(v) * 1000) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    grid = BEVGrid(x=(-50.0, 50.0), y=(-50.0, 50.0), resolution=0.5)
    depths, stride, z_range, batch, channels, size = depth_values(4.0, 45.0, 1.0), 16, (-10.0, 10.0), 4, 64, (352, 128)
    print(f"device {dev}, threads {torch.get_num_threads()}, grid {grid.shape[1]}x{grid.shape[2]}, D={len(depths)}, "
          f"8x22 features, C={channels}, batch {batch}; forward + backward, ms (min / median of {args.repeats}, interleaved)")
    print(f"{'cameras':>7} {'reference':>15} {'vrkit segment':>15} {'speed-up':>9} {'vrkit index_add':>16} {'speed-up':>9} {'index build':>12}")
    for rig_name in ("nuscenes_front", "nuscenes_6cam"):
        K, E = lss_cameras(rig_name, batch, torch.float64)
        n = K.shape[1]
        rows = n * len(depths) * 8 * 22
        geometry = frustum_points(K, E, size, stride, depths).to(dev)
        K, E = K.to(dev), E.to(dev)
        gen = torch.Generator().manual_seed(0)
        feats64 = torch.rand(batch, n, len(depths), 8, 22, channels, generator=gen, dtype=torch.float64).to(dev)
        grad = torch.rand(batch, channels, *grid.shape[1:], generator=gen, dtype=torch.float64).to(dev)
        poolers = {m: FrustumPooler(grid, depths, stride, z_range, method=m) for m in ("segment", "index_add")}
        methods = {
            "reference": lambda x, K, E, g: reference_pool(x, g, grid, z_range),
            **{m: (lambda p: lambda x, K, E, g: p(x, K, E, size))(p) for m, p in poolers.items()},
        }
        # Equality in float64, where the cumsum's rounding cannot blur the comparison.
        results = {}
        for name, f in methods.items():
            x = feats64.clone().requires_grad_(True)
            out = f(x, K, E, geometry)
            out.backward(grad)
            results[name] = (out.detach(), x.grad)
        for name in poolers:
            torch.testing.assert_close(results[name][0], results["reference"][0], rtol=1e-9, atol=1e-9)
            torch.testing.assert_close(results[name][1], results["reference"][1], rtol=1e-9, atol=1e-9)

        # Timing in float32; the one-off index build (per calibration) is timed on its own.
        feats = feats64.float().requires_grad_(True)
        grad32, geom32, K32, E32 = grad.float(), geometry.float(), K.float(), E.float()
        for p in poolers.values():
            p.clear()
        t = time.perf_counter()
        poolers["segment"].plan(K32, E32, size, rows)
        sync()
        build = (time.perf_counter() - t) * 1000

        def runner(f):
            def run():
                feats.grad = None
                f(feats, K32, E32, geom32).backward(grad32)
                sync()
            return run

        fns = {name: runner(f) for name, f in methods.items()}
        for fn in fns.values():
            fn()  # warm-up
        ms = interleaved(fns, args.repeats)
        fmt = lambda m: f"{ms[m][0]:6.1f} / {ms[m][1]:6.1f}"
        up = lambda m: f"{ms['reference'][0] / ms[m][0]:8.1f}x"
        print(f"{n:>7} {fmt('reference'):>15} {fmt('segment'):>15} {up('segment'):>9} {fmt('index_add'):>16} {up('index_add'):>9} {build:>10.1f}ms")
    print("outputs and gradients of both vrkit methods equal the reference's (float64, 1e-9); target speed-up >= 5x (min vs min)")


if __name__ == "__main__":
    main()
