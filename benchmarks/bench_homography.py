"""Throughput of ``HomographySynthesizer.warp`` at 480x224, batch 16, cold and warm, against baselines.

Measured in this process on the same images and device, the runs interleaved round by round (each
round times every variant once, so a busy machine slows them alike):
- vrkit cold: the first call for a calibration, its grid cache emptied just before (untimed), so
  the call computes the sampling grid (both homographies per pixel in float64, the per-pixel
  choice, the valid mask) and then warps; this is what a new rig costs;
- vrkit warm: the same call with the grid cached per calibration pair, what a data set of one rig
  sees after its first batch;
- ``kornia.geometry.transform.warp_perspective`` with the rotation-only homography, which computes
  its grid on every call (the simplest warp that does the job for a pitch change; no valid mask,
  no ground plane);
- a plain ``images.clone()`` (the memory-bandwidth floor).

It prints, per variant, the median images/s and the range over rounds, then vrkit's throughput as
a multiple of kornia's for cold and warm (median and per-round range; below 1x vrkit is slower).
Target: >= 300 images/s on the 2-core development machine, judged on both cold and warm.

Run: ``.venv/bin/python benchmarks/bench_homography.py [--repeats 25] [--batch 16] [--device cpu]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from vrkit.rig import preset
from vrkit_homography import HomographySynthesizer, rotation_homography


def _interleaved(fns: dict, repeats: int, before: dict | None = None) -> dict[str, list[float]]:
    """Wall seconds of each call, ``repeats`` rounds after one warm-up round; ``before[name]``
    runs untimed just before each call of ``name``."""
    before = before or {}
    times = {name: [] for name in fns}
    for round_ in range(repeats + 1):
        for name, fn in fns.items():
            if name in before:
                before[name]()
            start = time.perf_counter()
            fn()
            if round_:
                times[name].append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    dev = torch.device(args.device)
    B, W, H = args.batch, args.width, args.height

    source = preset("nuscenes_front").resized(W, H)
    target = source.perturb(pitch=math.radians(-5.0), height=0.2)
    K_s = source.intrinsics_tensor(torch.float64, dev)[None].expand(B, -1, -1, -1)
    T_s = source.extrinsics_tensor(torch.float64, dev)[None].expand(B, -1, -1, -1)
    K_t = target.intrinsics_tensor(torch.float64, dev)[None].expand(B, -1, -1, -1)
    T_t = target.extrinsics_tensor(torch.float64, dev)[None].expand(B, -1, -1, -1)
    images = torch.rand(B, 1, 3, H, W, device=dev)
    warm_synth, cold_synth = HomographySynthesizer(), HomographySynthesizer()

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    import kornia

    Hm = rotation_homography(K_s, T_s, K_t, T_t)[:, 0].float()
    flat = images[:, 0]

    def warp(synth):
        synth.warp(images, K_s, T_s, K_t, T_t, (H, W))
        sync()

    def kornia_rotation():
        kornia.geometry.transform.warp_perspective(flat, Hm, (H, W), align_corners=True)
        sync()

    def copy():
        images.clone()
        sync()

    fns = {
        "vrkit cold": lambda: warp(cold_synth),
        "vrkit warm": lambda: warp(warm_synth),
        "kornia": kornia_rotation,
        "clone": copy,
    }
    labels = {
        "vrkit cold": "HomographySynthesizer.warp, cold (grid computed, cache emptied)",
        "vrkit warm": "HomographySynthesizer.warp, warm (grid cached per calibration)",
        "kornia": "kornia warp_perspective (rotation only, no mask; grid every call)",
        "clone": "plain clone (memory floor)",
    }
    # The synthesizer caches grids in this dict keyed by calibration pair: emptying it makes the
    # next call the first one for this calibration.
    with torch.inference_mode():
        times = _interleaved(fns, args.repeats, before={"vrkit cold": cold_synth._grid_cache.clear})
    print(f"device {dev}, {torch.get_num_threads()} threads, {W}x{H}, batch {B}, "
          f"{args.repeats} interleaved rounds (wall clock): median images/s [min-max]")
    for name, ts in times.items():
        rates = sorted(B / t for t in ts)
        print(f"{labels[name]:<68} {statistics.median(rates):8.1f}  [{rates[0]:.1f}-{rates[-1]:.1f}]")
    for name in ("vrkit cold", "vrkit warm"):
        # Per round: vrkit's throughput over kornia's, both measured in that round.
        ratios = sorted(k / v for k, v in zip(times["kornia"], times[name]))
        rate = statistics.median(B / t for t in times[name])
        print(f"{name} / kornia: {statistics.median(ratios):.2f}x [{ratios[0]:.2f}-{ratios[-1]:.2f}] "
              f"(above 1x vrkit is faster); target >= 300 images/s: {'met' if rate >= 300 else 'NOT met'}")


if __name__ == "__main__":
    main()
