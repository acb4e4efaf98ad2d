"""Training-sample cost of BEV labels: what a flipped or re-rasterised sample costs the data loader.

Three ways to get a mirrored training sample of the built-in world (176x96, 100x100 grid):
- ``mirror``: the runner's fast path, flipping the stored tensors (``vrkit.prepared.mirror_sample``);
- ``rasterize``: the datamodule's path, re-rasterising the mirrored boxes (``BEVFrameDataset``), which
  extrinsic augmentation needs because it rotates the boxes;
- ``per-box``: the same with the visibility map rasterised one box at a time (the previous code),
  the baseline of the ratio.

Run: ``.venv/bin/python benchmarks/bench_bev_labels.py [--frames 40]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def per_box_visibility(grid, boxes) -> torch.Tensor:
    """The previous visibility map: one full rasterisation per box."""
    out = torch.zeros(grid.shape, dtype=torch.float32)
    for k in range(len(boxes)):
        one = grid.rasterize(boxes.select(torch.arange(len(boxes)) == k))
        out = torch.maximum(out, one * float(boxes.visibility[k]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from vrkit.data import BEVGrid
    from vrkit.prepared import PreparedSamples, mirror_sample, pack_frames
    from vrkit.training import BEVFrameDataset, ImageAugmentation
    from vrkit.training import datamodule
    from vrkit_procedural import ProceduralWorld

    grid = BEVGrid(x=(0.0, 50.0), y=(-25.0, 25.0), resolution=0.5)
    world = ProceduralWorld(scenes={"train": max(1, args.frames // 8)}, frames_per_scene=8, lidar=False)
    frames = [f for f in world.frames("train")][: args.frames]
    stored = PreparedSamples(pack_frames(frames, grid))
    flip = ImageAugmentation(resize=(1.0, 1.0), rotate_deg=0.0, flip=1.0)
    dataset = BEVFrameDataset(frames, grid, augment=flip)
    boxes = sum(len(f.boxes) for f in frames) / len(frames)

    def run(fn) -> float:
        start = time.perf_counter()
        for i in range(len(frames)):
            fn(i)
        return (time.perf_counter() - start) / len(frames)

    t_mirror = run(lambda i: mirror_sample(stored[i]))
    t_raster = run(lambda i: dataset.transform(frames[i], np.random.default_rng(i)))
    # The datamodule gets labels and visibility from labels_and_visibility: swap in the old pair.
    fast = datamodule.labels_and_visibility
    datamodule.labels_and_visibility = lambda grid, boxes: (grid.rasterize(boxes), per_box_visibility(grid, boxes))
    try:
        t_per_box = run(lambda i: dataset.transform(frames[i], np.random.default_rng(i)))
    finally:
        datamodule.labels_and_visibility = fast
    print(f"{len(frames)} frames of the built-in world, {boxes:.0f} boxes each, 100x100 grid, 1 thread")
    print(f"mirror (stored tensors): {1000 * t_mirror:.2f} ms/sample")
    print(f"rasterize (mirrored boxes): {1000 * t_raster:.2f} ms/sample")
    print(f"per-box visibility (baseline): {1000 * t_per_box:.2f} ms/sample")
    print(f"ratio rasterize / baseline: {t_raster / t_per_box:.2f}x; mirror / baseline: {t_mirror / t_per_box:.3f}x")


if __name__ == "__main__":
    main()
