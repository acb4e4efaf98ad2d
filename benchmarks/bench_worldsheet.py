"""Worldsheet speed at 352x128: transform throughput, training step time, the renderer's share.

Measured in this process, same images, same device:
- transform throughput (frames/s) of ``WorldsheetSynthesizer.synthesize`` (network + mesh render)
  and of ``DepthMeshSynthesizer`` (mesh render only), beside ``HomographySynthesizer`` (the
  baseline) for a pitch -5 deg, height +0.2 m rig change;
- one training step (paper Eq. 1-2: two neighbours rendered into frame n, SSIM + ML + AM, and LS
  with a synthetic sparse lidar) at batch ``--batch``;
- the lattice-mesh renderer's forward + backward against the network's forward + backward on the
  same step's images (the issue's rule: the renderer must take less time than the network).

Run: ``.venv/bin/python benchmarks/bench_worldsheet.py [--repeats 3] [--batch 4] [--rows 17 --cols 33]``
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from vrkit.testing import BoringDataset
from vrkit_homography import HomographySynthesizer
from vrkit_worldsheet import DepthMeshSynthesizer, WorldsheetSynthesizer
from vrkit_worldsheet.geometry import render_lattice
from vrkit_worldsheet.training import SequenceTriplets, WorldsheetModule, _collate


def _time(fn, repeats: int) -> float:
    """Fastest of ``repeats`` runs after a warm-up: on a shared machine the minimum is the least noisy."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _time_once(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--width", type=int, default=352)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--rows", type=int, default=17)
    parser.add_argument("--cols", type=int, default=33)
    args = parser.parse_args()
    torch.manual_seed(0)
    W, H, B = args.width, args.height, args.batch

    data = BoringDataset(num_frames=max(B + 2, 3), width=W, height=H)
    frames = data.frames("train")
    target = frames[0].rig.perturb(pitch=math.radians(-5.0), height=0.2)
    ws = WorldsheetSynthesizer(rows=args.rows, cols=args.cols, batch_size=B)
    mesh = DepthMeshSynthesizer()
    homography = HomographySynthesizer()
    depth = torch.full((1, 1, H, W), 12.0)
    depth_frame = frames[1].replace(depth=depth)

    t_ws = _time(lambda: ws.synthesize(frames[1], target), args.repeats)
    t_mesh = _time(lambda: mesh.synthesize(depth_frame, target), args.repeats)
    t_h = _time(lambda: homography.synthesize(frames[1], target), args.repeats)

    # One training step with every switch on; a synthetic lidar (every 4th pixel of every 4th row).
    triplets = SequenceTriplets(frames, ws.depth_masks)
    for i in range(len(triplets)):
        triplets._rig_index(triplets.frames[triplets.items[i][0]].rig)
    module = WorldsheetModule(ws, triplets.rigs)
    opt = module.configure_optimizers()
    batch = _collate([triplets[i] for i in range(B)])
    lidar = torch.zeros_like(batch["lidar_t"])
    lidar[..., ::4, ::4] = 10.0
    batch.update(lidar_t=lidar, lidar_s=lidar[:, None].repeat(1, 2, 1, 1, 1, 1), has_lidar=torch.ones(B, dtype=torch.bool))
    ws.net.train()

    def step():
        loss = module.losses(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    t_step = _time(step, args.repeats)

    # The step's network and renderer parts alone, on the step's 2B source images.
    src = batch["sources"].reshape(-1, 3, H, W)
    cams = [c for r in [triplets.rigs[int(k)] for k in batch["rig"]] for _ in range(2) for c in r.cameras]
    models = [c.model for c in cams]
    poses = batch["source_to_target"].reshape(-1, 4, 4)

    def network():
        d, o = ws.predict(src, cams)
        (d.sum() + o.sum()).backward()

    with torch.no_grad():
        d0, o0 = ws.predict(src, cams)

    def renderer():
        d, o = d0.clone().requires_grad_(), o0.clone().requires_grad_()
        out = render_lattice(src, d, o, models, models, poses, (H, W))
        (out.image.sum() + out.depth.sum()).backward()

    # Interleaved, so both see the same load on a shared machine.
    network(), renderer()
    t_net, t_render = math.inf, math.inf
    for _ in range(args.repeats):
        t_net = min(t_net, _time_once(network))
        t_render = min(t_render, _time_once(renderer))

    print(f"cpu, {torch.get_num_threads()} threads, {W}x{H}, Worldsheet lattice {args.rows}x{args.cols}, best of {args.repeats}")
    print(f"transform: worldsheet {1 / t_ws:7.1f} frames/s | mesh (known depth) {1 / t_mesh:7.1f} frames/s | "
          f"homography {1 / t_h:7.1f} frames/s (worldsheet is {t_ws / t_h:.1f}x slower than homography)")
    print(f"training step (batch {B}, SSIM+ML+AM+LS): {t_step * 1000:8.0f} ms")
    print(f"network fwd+bwd on {2 * B} images: {t_net * 1000:8.0f} ms | renderer fwd+bwd (one render of {2 * B}): "
          f"{t_render * 1000:8.0f} ms | renderer / network = {t_render / t_net:.2f} "
          f"({'renderer faster: met' if t_render < t_net else 'NOT met'})")
    print(f"renderer share of a step (2 renders with LS: into frame n and into the own view): {2 * t_render / t_step:.0%}")


if __name__ == "__main__":
    main()
