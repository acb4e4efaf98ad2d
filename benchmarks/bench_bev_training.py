"""Training throughput and peak memory of the LSS and CVT plugins at their default (small) size.

Each model is measured in its own subprocess so ``ru_maxrss`` (peak resident memory) is its own.
Default size: 176x96 images of one nuScenes front camera, a 100x100 grid at 0.5 m (x 0..50,
y -25..25), batch 8, the models' default options. With ``--fit STEPS`` it also trains each model
for STEPS steps on rendered toy frames (``vrkit.training.toy``) and reports the source-rig
vehicle IoU on a held-out test split, with the wall time.

Run: ``.venv/bin/python benchmarks/bench_bev_training.py [--steps 20] [--fit 1000]``
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import torch

GRID = dict(x=(0.0, 50.0), y=(-25.0, 25.0), resolution=0.5)


def _model(name: str):
    from vrkit.data import BEVGrid

    grid = BEVGrid(**GRID)
    if name == "lss":
        from vrkit_lss import LSSModel

        return LSSModel(grid=grid), dict(lr=3e-3, schedule="onecycle", loss="bce")
    from vrkit_cvt import CVTModel

    return CVTModel(grid=grid), dict(lr=2e-3, schedule="onecycle", loss="bce")


def measure(name: str, steps: int, batch: int) -> dict:
    """Samples per second of full training steps (forward, loss, backward, AdamW) on fixed batches."""
    from vrkit.rig import preset
    from vrkit.training import bev_loss

    torch.manual_seed(0)
    model, _ = _model(name)
    rig = preset("nuscenes_front").resized(176, 96)
    K = rig.intrinsics_tensor()[None].expand(batch, -1, -1, -1)
    E = rig.extrinsics_tensor()[None].expand(batch, -1, -1, -1)
    images = torch.rand(batch, 1, 3, 96, 176)
    target = (torch.rand(batch, *model.grid.shape) < 0.02).float()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    times = []
    for i in range(steps + 3):
        t = time.perf_counter()
        loss = bev_loss(model(images, K, E), target)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if i >= 3:  # warm-up steps excluded
            times.append(time.perf_counter() - t)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    params = sum(p.numel() for p in model.parameters())
    return {"model": name, "samples_per_s": batch / statistics.median(times), "peak_rss_mb": peak_mb, "params": params}


def fit(name: str, steps: int, batch: int, train_frames: int, test_frames: int) -> dict:
    """Train on rendered toy frames of the source rig and test on a held-out split of it."""
    import lightning as L

    from vrkit.training import BEVDataModule, BEVTask
    from vrkit.training.toy import ToyBoxWorld

    torch.manual_seed(0)
    model, options = _model(name)
    t0 = time.perf_counter()
    world = ToyBoxWorld(num_frames=train_frames)
    train = list(world.frames("train"))
    test = {"source": list(ToyBoxWorld(num_frames=test_frames).frames("test"))}
    render_s = time.perf_counter() - t0
    dm = BEVDataModule(model.grid, train, test=test, batch_size=batch)
    task = BEVTask(model, **options)
    trainer = L.Trainer(max_steps=steps, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0, gradient_clip_val=5.0, accelerator="cpu")
    t1 = time.perf_counter()
    trainer.fit(task, dm)
    train_s = time.perf_counter() - t1
    (result,) = trainer.test(task, dm, verbose=False)
    return {"model": name, "steps": steps, "batch": batch, "train_frames": train_frames, "iou_source": result["test/iou/source"],
            "train_s": train_s, "render_s": render_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--fit", type=int, default=0, help="also train this many steps on toy frames and report IoU")
    parser.add_argument("--train-frames", type=int, default=2000)
    parser.add_argument("--test-frames", type=int, default=300)
    parser.add_argument("--models", default="lss,cvt")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        what, name = args.child.split(":")
        out = measure(name, args.steps, args.batch) if what == "speed" else fit(name, args.fit, args.batch, args.train_frames, args.test_frames)
        print(json.dumps(out))
        return
    print(f"torch threads {torch.get_num_threads()}; 176x96, 1 camera, 100x100 grid, batch {args.batch}")
    jobs = [("speed", m) for m in args.models.split(",")] + ([("fit", m) for m in args.models.split(",")] if args.fit else [])
    for what, name in jobs:
        cmd = [sys.executable, __file__, "--child", f"{what}:{name}", "--steps", str(args.steps), "--batch", str(args.batch),
               "--fit", str(args.fit), "--train-frames", str(args.train_frames), "--test-frames", str(args.test_frames)]
        res = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
        if what == "speed":
            print(f"{name}: {res['samples_per_s']:.1f} training samples/s, peak RSS {res['peak_rss_mb']:.0f} MB, {res['params'] / 1e6:.2f} M parameters")
        else:
            print(f"{name}: source-rig IoU {res['iou_source']:.3f} after {res['steps']} steps x {res['batch']} "
                  f"({res['train_frames']} frames) in {res['train_s'] / 60:.1f} min (rendering {res['render_s']:.0f} s)")


if __name__ == "__main__":
    main()
