"""The reference LSS and CVT variants at the published configurations: train step, memory, FLOPs.

For LSS (128x352, 41 depth bins, 200x200 grid) and CVT (224x480, cvt.yaml) at batch 4 x 6
cameras and 1 x 1, each in a fresh process (so peak memory is that configuration's own): the
median time of a train step (forward, the preset's loss, backward, the preset's optimiser), the
peak resident memory, the parameters, the forward FLOPs (``torch.utils.flop_counter``), and where
the time goes (each part timed forward and backward on its own, at the step's shapes).

Baselines:
- The official codes, measured on this kind of machine (2 threads, nothing else running, median
  B4N6 train step; nv-tlabs/lift-splat-shoot and bradyz/cross_view_transformers built outside
  this repository with random weights): the figures in ``OFFICIAL`` below. The ratio printed is
  official time / vrkit time (above 1: vrkit is faster). Their code is not in this repository.
- In this process: CVT's cross-view attention written plainly (one softmax over the whole
  logits tensor, as the official code does) against vrkit's blocked attention, and the
  EfficientNet trunk in the default (NCHW) layout against channels-last.

Run: ``.venv/bin/python benchmarks/bench_reference_models.py [--repeats 3] [--only lss-4x6]``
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

#: Median train-step seconds and peak memory (GB) of the official codes, B4N6 and 1x1 (see above).
OFFICIAL = {"lss-4x6": (11.3, 3.8), "lss-1x1": (1.53, None), "cvt-4x6": (32.2, 6.5), "cvt-1x1": (0.86, None)}
CONFIGS = {"lss-4x6": ("lss", 4, 6), "lss-1x1": ("lss", 1, 1), "cvt-4x6": ("cvt", 4, 6), "cvt-1x1": ("cvt", 1, 1)}


def _setup(kind: str, batch: int, cameras: int):
    from vrkit.data.bev import BEVGrid
    from vrkit.testing import bev_inputs
    from vrkit_cvt import CVTModel
    from vrkit_lss import LSSModel

    grid = BEVGrid()
    if kind == "lss":
        model, (H, W) = LSSModel(grid=grid, variant="reference"), (128, 352)
    else:
        model, (H, W) = CVTModel(grid=grid, variant="reference"), (224, 480)
    images, K, E = bev_inputs(batch, cameras, H, W, seed=0)
    K = K.clone()
    K[..., 0, 0] = K[..., 1, 1] = 0.7 * W  # about nuScenes' field of view
    target = (torch.rand(batch, *grid.shape, generator=torch.Generator().manual_seed(0)) > 0.95).float()
    return model, (images, K, E), target


def _median(fn, repeats: int) -> float:
    fn()  # warm-up: allocations, the pooling plan, oneDNN's kernel choice
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _forward_backward(fn, *inputs):
    """A closure running ``fn(*inputs)`` forward and backward (the weights, and inputs that need gradients, get them)."""

    def run():
        out = fn(*inputs)
        outs = out if isinstance(out, (list, tuple)) else [out]
        sum(o.float().mean() for o in outs).backward()

    return run


def one(name: str, repeats: int) -> dict:
    from torch.utils.flop_counter import FlopCounterMode

    from vrkit.training.losses import bev_loss

    torch.set_num_threads(2)
    kind, batch, cameras = CONFIGS[name]
    model, (images, K, E), target = _setup(kind, batch, cameras)
    model.train()
    preset = type(model).training_preset({"variant": "reference"})
    opt_cls = torch.optim.Adam if preset["train.optimizer"] == "adam" else torch.optim.AdamW
    opt = opt_cls(model.parameters(), lr=preset["train.lr"], weight_decay=preset["train.weight_decay"])
    loss_name = preset["train.loss"]

    def step():
        opt.zero_grad(set_to_none=True)
        loss = bev_loss(model(images, K, E), target, None, loss_name, 2.13, 2.0, None)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), preset["train.gradient_clip_val"])
        opt.step()

    seconds = _median(step, repeats)
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # KiB on Linux
    model.eval()
    with FlopCounterMode(display=False) as counter:
        model(images, K, E)
    model.train()
    parts = _parts(kind, model, images, K, E, repeats)
    return {"name": name, "seconds": seconds, "peak_gb": peak_gb, "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
            "gflop_forward": counter.get_total_flops() / 1e9, "parts": parts}


def _parts(kind: str, model, images, K, E, repeats: int) -> dict[str, float]:
    """Forward + backward seconds of each part on its own, at the step's shapes."""
    b, n, _, H, W = images.shape
    flat = images.flatten(0, 1)
    out: dict[str, float] = {}
    if kind == "lss":
        x = (flat - model.mean) / model.std  # images need no gradient: only the weights do
        out["image trunk + depth net"] = _median(_forward_backward(model.camencode, x), repeats)
        with torch.no_grad():
            depth, context = model.lift(images)
        feats = (depth.unsqueeze(-1) * context.permute(0, 1, 3, 4, 2).unsqueeze(2)).requires_grad_()
        out["pooling"] = _median(_forward_backward(lambda f: model.pooler(f, K, E, (W, H)), feats), repeats)
        with torch.no_grad():
            bev = model.pooler(feats, K, E, (W, H))
        out["BEV encoder"] = _median(_forward_backward(model.bevencode, bev.requires_grad_()), repeats)
    else:
        enc = model.encoder
        x = (flat - enc.mean) / enc.std
        out["image trunk"] = _median(_forward_backward(enc.backbone, x), repeats)
        with torch.no_grad():
            features = [f.detach() for f in enc.backbone(x)]

        def cross_views(*feats):
            q = enc.bev_embedding.learned_features.expand(b, -1, -1, -1)
            for cv, f, layer in zip(enc.cross_views, feats, enc.layers):
                q = layer(cv(q, enc.bev_embedding, f.unflatten(0, (b, n)), K.inverse(), E, (W, H)))
            return q

        out["cross-view attention + bottlenecks"] = _median(_forward_backward(cross_views, *[f.requires_grad_() for f in features]), repeats)
        with torch.no_grad():
            z = cross_views(*features)
        out["decoder + head"] = _median(_forward_backward(lambda t: model.to_logits(model.decoder(t)), z.requires_grad_()), repeats)
    return out


def attention_baseline(repeats: int) -> None:
    """CVT's scale-0 attention at B4N6 (625 queries, 6 x 6720 keys, 4 x 32 heads), plain against blocked."""
    from vrkit_cvt.reference import joint_camera_attention

    torch.set_num_threads(2)

    def plain(q, k, v):  # the official computation: the whole logits tensor, one softmax over cameras x keys
        logits = (q @ k.transpose(-1, -2)).permute(0, 1, 3, 2, 4).flatten(-2)
        return logits.softmax(-1) @ v.flatten(2, 3)

    gen = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(4, 4, 6, L, 32, generator=gen).requires_grad_() for L in (625, 6720, 6720))
    a, b = plain(q * 0.17, k, v), joint_camera_attention(q * 0.17, k, v)
    assert torch.allclose(a, b, atol=1e-5), "blocked attention differs from the plain one"
    t_plain = _median(_forward_backward(plain, q, k, v), repeats)
    t_blocked = _median(_forward_backward(joint_camera_attention, q, k, v), repeats)
    big = 4 * 4 * 6 * 625 * 6720 * 4 / 1e9
    print(f"  CVT scale-0 attention fwd+bwd: plain {t_plain:.2f} s, blocked {t_blocked:.2f} s: {t_plain / t_blocked:.2f}x "
          f"(the plain one holds {big:.1f} GB logits and as much again of probabilities; blocked: one 8 MB block)")


def layout_baseline(repeats: int) -> None:
    """The CVT trunk (EfficientNet-B4 to block 10) on 24 images of 224x480, NCHW against channels-last."""
    from vrkit.data.bev import BEVGrid
    from vrkit_cvt import CVTModel

    torch.set_num_threads(2)
    layers = CVTModel(grid=BEVGrid(), variant="reference").encoder.backbone.layers.train()
    x = torch.rand(24, 3, 224, 480)

    def trunk(t):
        out = []
        for layer in layers:
            t = layer(t)
            out.append(t)
        return [out[1], out[3]]

    t_last = _median(_forward_backward(trunk, x.contiguous(memory_format=torch.channels_last)), repeats)
    layers.to(memory_format=torch.contiguous_format)
    t_nchw = _median(_forward_backward(trunk, x), repeats)
    print(f"  CVT trunk fwd+bwd, 24 images: NCHW {t_nchw:.2f} s, channels-last {t_last:.2f} s: {t_nchw / t_last:.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", choices=sorted(CONFIGS), action="append")
    parser.add_argument("--one", choices=sorted(CONFIGS), help=argparse.SUPPRESS)  # child process mode
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.repeats)))
        return
    print(f"reference variants, median of {args.repeats} train steps, 2 threads, one fresh process per configuration")
    for name in args.only or list(CONFIGS):
        res = subprocess.run([sys.executable, __file__, "--one", name, "--repeats", str(args.repeats)],
                             capture_output=True, text=True, check=True)
        r = json.loads(res.stdout.strip().splitlines()[-1])
        official_s, official_gb = OFFICIAL[name]
        mem = f"{r['peak_gb']:.2f} GB peak RSS" + (f" (official {official_gb} GB)" if official_gb else "")
        print(f"{name}: train step {r['seconds']:.2f} s (official {official_s} s: {official_s / r['seconds']:.2f}x), {mem}, "
              f"{r['params_m']:.2f} M parameters, {r['gflop_forward']:.0f} GFLOP forward")
        for part, s in r["parts"].items():
            print(f"    {part:<40} {s:6.2f} s fwd+bwd")
    print("in-process baselines:")
    attention_baseline(args.repeats)
    layout_baseline(args.repeats)


if __name__ == "__main__":
    main()
