"""Data-loader throughput on nuScenes-sized images: 6 x 1600x900 JPEGs per sample, against ``num_workers``.

    .venv/bin/python benchmarks/bench_nuscenes_loader.py [--samples 24] [--workers 0,1,2] [--rounds 2]
        [--image-size 352x198 | native] [--batch 4]

A nuScenes-format folder is generated (the tables of ``bench_nuscenes_index.generate`` with six
cameras, and a distinct 1600x900 JPEG for every camera of every sample: smooth colour fields,
edges and noise, so that a file is about the size of a nuScenes one, not the size of pure noise).
Samples are read through vrkit's own reader, ``NuScenesAdapter.frames(split)`` (the lazy frames
every vrkit stage reads: JPEG decode, resize with ``INTER_AREA`` to ``image_size`` and the crop,
float conversion, boxes and poses), in a ``torch.utils.data.DataLoader`` with ``num_workers`` 0,
1 and 2 (batch ``--batch``), one whole pass per measurement, worker start-up included, the
settings taking turns round by round so that a busy machine slows them alike. The image size
defaults to the official LSS view that ``recipes/paper/official_checkpoint.yaml`` reads
(352x198, then rows 48..175); ``native`` keeps 1600x900 (a 104 MB float sample to move from a
worker).

Baseline, in this process: ``cv2.imread`` of the same six files per sample and nothing else
(the decode alone). It prints samples/s per setting (median and range), the ratio to
``num_workers=0`` and to the baseline, and what the rate means for the full v1.0-trainval
(34,149 samples).

Note: ``vrkit run`` decodes a data set once, in its prepare stage, which reads frames in its own
process (the rate of ``num_workers=0`` here); ``train.num_workers`` sets the workers of the
training loader, which reads prepared tensors, not JPEGs.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_nuscenes_index import CHANNELS, VERSION, generate  # noqa: E402

FULL = 34_149


def natural_image(rng: np.random.Generator, w: int = 1600, h: int = 900) -> np.ndarray:
    """A picture with a photo's statistics, roughly: smooth fields, a few edges, sensor noise."""
    low = rng.uniform(0, 255, (9, 16, 3)).astype(np.float32)
    img = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(12):  # rectangles: buildings, cars, lane marks
        x0, y0 = int(rng.integers(0, w - 50)), int(rng.integers(h // 3, h - 20))
        cv2.rectangle(img, (x0, y0), (x0 + int(rng.integers(20, 300)), y0 + int(rng.integers(10, 200))),
                      tuple(float(v) for v in rng.uniform(0, 255, 3)), -1)
    img += rng.normal(0, 6, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_images(root: Path, samples: int, quality: int = 90) -> float:
    """A JPEG for every camera of the first ``samples`` key frames; returns the mean file size (bytes)."""
    rng = np.random.default_rng(1)
    sizes = []
    for k in range(samples):
        for channel in CHANNELS:
            path = root / "samples" / channel / f"sd{k}_{channel}.jpg"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), natural_image(rng), [cv2.IMWRITE_JPEG_QUALITY, quality])
            sizes.append(path.stat().st_size)
    return float(np.mean(sizes))


def stack_images(frames):
    """Collate: the batch's images ``[B, N, 3, H, W]`` (what a training loader would hand over)."""
    return torch.stack([f.images for f in frames])


def one_pass(frames, workers: int, batch: int) -> float:
    loader = DataLoader(frames, batch_size=batch, num_workers=workers, collate_fn=stack_images, shuffle=False)
    start = time.perf_counter()
    n = 0
    for images in loader:
        n += len(images)
    assert n == len(frames), (n, len(frames))
    return time.perf_counter() - start


def raw_decode(root: Path, samples: int) -> float:
    start = time.perf_counter()
    for k in range(samples):
        for channel in CHANNELS:
            assert cv2.imread(str(root / "samples" / channel / f"sd{k}_{channel}.jpg"), cv2.IMREAD_COLOR) is not None
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=24, help="samples generated (each 6 JPEGs)")
    parser.add_argument("--workers", default="0,1,2")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--image-size", default="352x198", help="WxH the reader resizes to (then LSS's crop), or native")
    args = parser.parse_args()
    workers = [int(w) for w in args.workers.split(",")]
    from vrkit_nuscenes import NuScenesAdapter

    with tempfile.TemporaryDirectory(prefix="vrkit-bench-loader-") as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        generate(root, args.samples, per_scene=max(2, min(40, args.samples // 2)), cameras=6, objects=34)
        mean_size = write_images(root, args.samples)
        if args.image_size == "native":
            options = {}
        else:
            w, h = (int(v) for v in args.image_size.split("x"))
            options = {"image_size": [w, h], "crop": [0, 48, w, 128]} if (w, h) == (352, 198) else {"image_size": [w, h]}
        import json

        scenes = [sc["name"] for sc in json.loads((root / VERSION / "scene.json").read_text())]
        data = NuScenesAdapter(root, version=VERSION, cameras=list(CHANNELS), lidar=False, splits={"all": scenes}, **options)
        frames = data.frames("all")
        shape = tuple(frames[0].images.shape)
        print(f"{args.samples} samples x 6 JPEGs of 1600x900 (mean {mean_size / 1e3:.0f} kB, quality 90), generated in "
              f"{time.perf_counter() - t:.0f} s; frames read as {list(shape)} float32 ({np.prod(shape) * 4 / 1e6:.1f} MB a sample); "
              f"torch {torch.get_num_threads()} threads, batch {args.batch}, {args.rounds} interleaved rounds, wall clock")

        times: dict[str, list[float]] = {"raw": []}
        times.update({f"w{w}": [] for w in workers})
        raw_decode(root, args.samples)  # the page cache warm for everyone
        for _ in range(args.rounds):
            times["raw"].append(raw_decode(root, args.samples))
            for w in workers:
                times[f"w{w}"].append(one_pass(frames, w, args.batch))
        rate = {k: [args.samples / t for t in v] for k, v in times.items()}
        med = {k: statistics.median(v) for k, v in rate.items()}
        print(f"  baseline, cv2.imread of the 6 files alone:      {med['raw']:6.1f} samples/s "
              f"[{min(rate['raw']):.1f}-{max(rate['raw']):.1f}]  ({med['raw'] * 6:.0f} JPEGs/s)")
        first = f"w{workers[0]}"
        for w in workers:
            k = f"w{w}"
            print(f"  vrkit reader, DataLoader num_workers={w}:        {med[k]:6.1f} samples/s [{min(rate[k]):.1f}-{max(rate[k]):.1f}]  "
                  f"{med[k] / med[first]:.2f}x num_workers={workers[0]}, {med[k] / med['raw']:.2f}x the decode alone; "
                  f"full trainval ({FULL} samples): {FULL / med[k] / 60:.0f} min")
        print("  (vrkit run decodes once, in the prepare stage, at the num_workers=0 rate; train.num_workers acts on prepared tensors)")


if __name__ == "__main__":
    main()
