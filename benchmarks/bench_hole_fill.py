"""What filling a preview's holes costs: ``fill_holes`` against the homography warp that made them.

A preview evaluation fills the holes of every synthesized test frame before the model sees them
(``holes: nearest``). Measured in this process on the same frames, the runs interleaved round by
round (a busy machine slows them alike): 96 uint8 frames of one 176x96 camera (a preview's test
split in the CPU recipes) pitched down 8 degrees by the homography synthesizer, whose band of
holes is 23% of the pixels;

- ``fill_holes`` (nearest valid pixel, OpenCV's distance transform with labels);
- the homography warp of the same 96 frames (``HomographySynthesizer.warp``, grid cached), the
  transform stage's own work, as the baseline.

It prints the median milliseconds of each, and the fill's time as a multiple of the warp's.

Run: ``.venv/bin/python benchmarks/bench_hole_fill.py [--repeats 15] [--frames 96]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from vrkit.data.holes import fill_holes
from vrkit.rig import preset
from vrkit_homography import HomographySynthesizer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--frames", type=int, default=96)
    args = parser.parse_args()
    source = preset("nuscenes_front").resized(176, 96)
    target = source.perturb(pitch=math.radians(-8))
    K_s, T_s = (torch.as_tensor(x, dtype=torch.float64) for x in (source.intrinsics_tensor(), source.extrinsics_tensor()))
    K_t, T_t = (torch.as_tensor(x, dtype=torch.float64) for x in (target.intrinsics_tensor(), target.extrinsics_tensor()))
    F = args.frames
    g = torch.Generator().manual_seed(0)
    images = torch.rand(F, 1, 3, 96, 176, generator=g)
    synth = HomographySynthesizer()

    def warp():
        return synth.warp(images, K_s.expand(F, -1, -1, -1), T_s.expand(F, -1, -1, -1),
                          K_t.expand(F, -1, -1, -1), T_t.expand(F, -1, -1, -1), (96, 176))

    warped, valid = warp()
    as_stored = (warped * 255).round().to(torch.uint8)
    print(f"{F} frames 176x96, pitch -8: {100 * (1 - float(valid.float().mean())):.1f}% of the pixels are holes")
    fns = {"fill_holes": lambda: fill_holes(as_stored, valid), "homography warp": warp}
    times: dict[str, list[float]] = {name: [] for name in fns}
    for round_ in range(args.repeats + 1):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            if round_:  # round 0 warms up
                times[name].append(time.perf_counter() - start)
    for name, t in times.items():
        print(f"{name:>16}: {1000 * statistics.median(t):7.1f} ms per {F} frames (range {1000 * min(t):.1f}-{1000 * max(t):.1f})")
    ratio = [a / b for a, b in zip(times["fill_holes"], times["homography warp"])]
    print(f"fill / warp: {statistics.median(ratio):.2f}x (per-round range {min(ratio):.2f}-{max(ratio):.2f})")


if __name__ == "__main__":
    main()
