"""Worldsheet speed at 352x128: transform throughput, training step time, the renderer's share.

Measured in this process, same images, same device, in wall-clock time; each figure is the median
and the range (min-max) of ``--repeats`` runs after a warm-up, and things that are compared take
turns run by run, so a busy machine slows them alike:
- transform throughput (frames/s) of ``WorldsheetSynthesizer.synthesize`` (network + mesh render)
  and of ``DepthMeshSynthesizer`` (mesh render only), beside ``HomographySynthesizer`` (the
  baseline, its sampling grid cached after the warm-up) for a pitch -5 deg, height +0.2 m rig
  change, interleaved, with worldsheet's time over homography's per round;
- one training step (paper Eq. 1-2: two neighbours rendered into frame n, SSIM + ML + AM, and LS
  with a synthetic sparse lidar) at batch ``--batch``;
- the lattice-mesh renderer's forward + backward against the network's forward + backward on the
  same step's images, interleaved, their ratio per round (the issue's rule: the renderer must take
  less time than the network, judged on the median ratio).

Run: ``.venv/bin/python benchmarks/bench_worldsheet.py [--repeats 5] [--batch 4] [--rows 17 --cols 33]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from vrkit.testing import BoringDataset
from vrkit_homography import HomographySynthesizer
from vrkit_worldsheet import DepthMeshSynthesizer, WorldsheetSynthesizer
from vrkit_worldsheet.geometry import render_lattice
from vrkit_worldsheet.training import SequenceTriplets, WorldsheetModule, _collate


def _interleaved(fns: dict, repeats: int) -> dict[str, list[float]]:
    """Wall seconds of each call over ``repeats`` rounds after a warm-up round, the functions
    taking turns so that on a shared machine each sees the same load."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return times


def _spread(ts: list[float], scale: float = 1.0, fmt: str = ".1f") -> str:
    """``median [min-max]`` of ``ts`` times ``scale``."""
    v = sorted(x * scale for x in ts)
    return f"{statistics.median(v):{fmt}} [{v[0]:{fmt}}-{v[-1]:{fmt}}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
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

    transforms = _interleaved({
        "worldsheet": lambda: ws.synthesize(frames[1], target),
        "mesh": lambda: mesh.synthesize(depth_frame, target),
        "homography": lambda: homography.synthesize(frames[1], target),
    }, args.repeats)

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

    t_step = _interleaved({"step": step}, args.repeats)["step"]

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

    parts = _interleaved({"network": network, "renderer": renderer}, args.repeats)
    t_net, t_render = parts["network"], parts["renderer"]
    # Ratios per round: both halves of a round saw the same load.
    share = [r / n for r, n in zip(t_render, t_net)]
    slower = [w / h for w, h in zip(transforms["worldsheet"], transforms["homography"])]
    fps = {name: [1 / t for t in ts] for name, ts in transforms.items()}

    print(f"cpu, {torch.get_num_threads()} threads, {W}x{H}, Worldsheet lattice {args.rows}x{args.cols}; "
          f"wall clock, median [min-max] of {args.repeats} runs (interleaved where compared)")
    print(f"transform frames/s: worldsheet {_spread(fps['worldsheet'])} | mesh (known depth) {_spread(fps['mesh'])} | "
          f"homography {_spread(fps['homography'])}; worldsheet / homography time {_spread(slower)}x")
    print(f"training step (batch {B}, SSIM+ML+AM+LS): {_spread(t_step, 1000, '.0f')} ms")
    print(f"network fwd+bwd on {2 * B} images: {_spread(t_net, 1000, '.0f')} ms | renderer fwd+bwd (one render of {2 * B}): "
          f"{_spread(t_render, 1000, '.0f')} ms | renderer / network = {_spread(share, fmt='.2f')} "
          f"({'renderer faster: met' if statistics.median(share) < 1 else 'NOT met'}, on the median)")
    print(f"renderer share of a step (2 renders with LS: into frame n and into the own view): "
          f"{2 * statistics.median(t_render) / statistics.median(t_step):.0%} (medians)")


if __name__ == "__main__":
    main()
