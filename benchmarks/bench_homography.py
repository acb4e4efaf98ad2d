"""Throughput of ``HomographySynthesizer.warp`` at 480x224, batch 16, against baselines in this process.

Baselines, same images, same device, same process:
- ``kornia.geometry.transform.warp_perspective`` with the rotation-only homography (the simplest
  warp that does the same job for a pitch change; no valid mask, no ground plane);
- a plain ``images.clone()`` (the memory-bandwidth floor).

The synthesizer's warp does more: it computes both the infinite and the ground-plane homography
per pixel in float64, picks one per pixel and returns a valid mask. That sampling grid depends only
on the calibrations and is cached per calibration pair, so the steady-state figure is what a data
set of one rig sees; the cold figure (a new synthesizer per batch, grid computed every time) is
printed too. Target: >= 300 images/s on the 2-core development machine.

Run: ``.venv/bin/python benchmarks/bench_homography.py [--repeats 5] [--batch 16]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from vrkit.rig import preset
from vrkit_homography import HomographySynthesizer, rotation_homography


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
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
    synth = HomographySynthesizer()

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    def ours():
        synth.warp(images, K_s, T_s, K_t, T_t, (H, W))
        sync()

    import kornia

    Hm = rotation_homography(K_s, T_s, K_t, T_t)[:, 0].float()
    flat = images[:, 0]

    def ours_cold():
        HomographySynthesizer().warp(images, K_s, T_s, K_t, T_t, (H, W))
        sync()

    def kornia_rotation():
        kornia.geometry.transform.warp_perspective(flat, Hm, (H, W), align_corners=True)
        sync()

    def copy():
        images.clone()
        sync()

    with torch.inference_mode():
        t_ours = _time(ours, args.repeats)
        t_cold = _time(ours_cold, args.repeats)
        t_kornia = _time(kornia_rotation, args.repeats)
        t_copy = _time(copy, args.repeats)
    rate = B / t_ours
    print(f"device {dev}, {torch.get_num_threads()} threads, {W}x{H}, batch {B}, median of {args.repeats}")
    print(f"HomographySynthesizer.warp (auto: ground + infinite, valid mask): {rate:8.1f} images/s")
    print(f"  the same, grid not cached (cold):                               {B / t_cold:8.1f} images/s")
    print(f"kornia warp_perspective (rotation only, no mask):               {B / t_kornia:8.1f} images/s")
    print(f"plain clone:                                                     {B / t_copy:8.1f} images/s")
    print(f"ratio ours / kornia rotation-only: {t_kornia / t_ours:.2f}x; target >= 300 images/s: "
          f"{'met' if rate >= 300 else 'NOT met'}")


if __name__ == "__main__":
    main()
