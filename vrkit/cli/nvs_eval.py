"""``vrkit nvs-eval``: view-synthesis quality against true target views (the paper's Table 2).

    vrkit nvs-eval --out nvs/ --size 176x64 --steps 300
    vrkit nvs-eval --out nvs/ --targets "pitch=-10;height=0.8" --methods identity,homography,mesh

A renderable data set (default ``procedural``) gives training frames (for the synthesizers that
need fitting), held-out test frames from the source rig, and the same test frames rendered from
every target rig: the truth. Each method synthesizes each target view from the source frame;
image L1, PSNR and SSIM are measured on the pixels it marks valid (coverage is reported beside
them), depth L1 (metres) on valid pixels that have true depth (not sky), and PSNR again on the
valid pixels that show a vehicle in the true target view (when the data set has semantics):
road and sky fill most of a driving image, but the vehicles are what a BEV model must find.

Methods: ``identity`` (the source image unchanged), ``homography``, ``ws`` (Worldsheet without
SSIM, ML, AM, LS), ``ws+ssim+ml+am``, ``ws+ssim+ml+am+ls`` (all: the paper's "Ours") and ``mesh``
(the lattice mesh from true depth: an upper bound). Writes ``nvs_table.md``, ``nvs_table.csv``,
``nvs_results.json``, ``nvs_grid.png`` (source, each method, true target view) and
``nvs_depth.png`` (each method's depth in the first target view beside the true depths).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vrkit.cache import atomic_write_bytes, atomic_write_text
from vrkit.cli import check_output_folder
from vrkit.cli.rig import parse_perturb, parse_size
from vrkit.errors import ConfigError

__all__ = ["METHODS", "PAPER_TARGETS", "nvs_metrics", "evaluate", "vehicle_ids", "add_parser", "run"]

#: The paper's six target rigs (degrees, metres).
PAPER_TARGETS = "pitch=-10;pitch=-5;pitch=5;depth=1.5;height=0.2;height=0.8"

#: Method name -> (synthesizer plugin or None for identity, options).
METHODS: dict[str, tuple[str | None, dict[str, Any]]] = {
    "identity": (None, {}),
    "homography": ("homography", {}),
    "ws": ("worldsheet", {"ssim": False, "min_loss": False, "automask": False, "lidar": False}),
    "ws+ssim+ml+am": ("worldsheet", {"ssim": True, "min_loss": True, "automask": True, "lidar": False}),
    "ws+ssim+ml+am+ls": ("worldsheet", {"ssim": True, "min_loss": True, "automask": True, "lidar": True}),
    "mesh": ("mesh", {}),
}


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("nvs-eval", help="measure view synthesis against true target views (paper Table 2)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--data", default="procedural", help="a renderable data set plugin (default: procedural)")
    p.add_argument("--option", action="append", default=[], metavar="K=V", help="a data set option (YAML value), repeatable")
    p.add_argument("--size", default="176x64", metavar="WxH", help="image size of the source rig (default 176x64)")
    p.add_argument("--train-scenes", type=int, default=2, help="procedural: training scenes (default 2)")
    p.add_argument("--test-scenes", type=int, default=1, help="procedural: test scenes (default 1)")
    p.add_argument("--frames-per-scene", type=int, default=12, help="procedural: frames per scene (default 12)")
    p.add_argument("--test-frames", type=int, default=8, help="test frames used, evenly spread (default 8)")
    p.add_argument("--targets", default=PAPER_TARGETS, help=f"target rigs, ';'-separated deltas (default: the paper's {PAPER_TARGETS!r})")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, from {','.join(METHODS)} (default all)")
    p.add_argument("--steps", type=int, default=200, help="Worldsheet training steps per variant (default 200)")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--rows", type=int, default=9, help="Worldsheet lattice rows (default 9)")
    p.add_argument("--cols", type=int, default=23, help="Worldsheet lattice columns (default 23)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--ws-option", action="append", default=[], metavar="K=V", help="extra Worldsheet option for every variant")
    p.add_argument("--accelerator", default="cpu", help="Lightning accelerator for fitting (default cpu)")
    p.add_argument("--seed", type=int, default=0)
    return p


def _methods(text: str) -> list[str]:
    names = [m.strip() for m in text.split(",") if m.strip()]
    for n in names:
        if n not in METHODS:
            raise ConfigError(f"unknown method {n!r}; expected some of {list(METHODS)}", key="--methods")
    if not names:
        raise ConfigError("expected at least one method", key="--methods")
    return names


def _yaml_options(items: Sequence[str], key: str) -> dict[str, Any]:
    import yaml

    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k.strip():
            raise ConfigError(f"expected KEY=VALUE, got {item!r}", key=key)
        out[k.strip()] = yaml.safe_load(v)
    return out


def _psnr(diff) -> float:
    return 10 * math.log10(1.0 / max(float((diff**2).mean()), 1e-10))


def nvs_metrics(pred, truth, valid, pred_depth=None, true_depth=None, focus=None) -> dict[str, float]:
    """Image L1, PSNR (dB), SSIM on ``valid`` pixels, coverage, depth L1 (m) where both depths
    exist, and ``focus_psnr``: PSNR on the valid pixels of the bool mask ``focus`` (NaN without one).

    Shapes: ``pred, truth [N, 3, H, W]`` in [0, 1], ``valid`` and ``focus [N, 1, H, W]`` bool, depths
    ``[N, 1, H, W]`` (0 = unknown). SSIM uses an 11x11 Gaussian window on the prediction with
    invalid pixels replaced by the truth, so holes do not bleed into their neighbours' scores.
    """
    import torch
    from kornia.metrics import ssim

    valid = valid.bool()
    m3 = valid.expand_as(pred)
    n = int(valid.sum())
    out = {"coverage": float(valid.float().mean())}
    if n == 0:
        return {**out, "l1": math.nan, "psnr": math.nan, "ssim": math.nan, "depth_l1": math.nan, "focus_psnr": math.nan}
    diff = (pred - truth)[m3]
    out["l1"] = float(diff.abs().mean())
    out["psnr"] = _psnr(diff)
    f3 = (valid & focus.bool()).expand_as(pred) if focus is not None else None
    out["focus_psnr"] = _psnr((pred - truth)[f3]) if f3 is not None and bool(f3.any()) else math.nan
    filled = torch.where(m3, pred, truth)
    out["ssim"] = float(ssim(filled.float(), truth.float(), 11)[m3].mean())
    if pred_depth is not None and true_depth is not None:
        ok = valid & (pred_depth > 0) & (true_depth > 0)
        out["depth_l1"] = float((pred_depth - true_depth).abs()[ok].mean()) if ok.any() else math.nan
    else:
        out["depth_l1"] = math.nan
    return out


def evaluate(synths: Mapping[str, Any], source_frames: Sequence, targets: Mapping[str, Sequence], progress: bool = True,
             focus_ids: Sequence[int] = ()):
    """``{method: {target: metrics}}`` plus each method's seconds per transformed frame.

    Args:
        synths: method name -> a ViewSynthesizer, or None for identity (the source image as is).
        source_frames: held-out frames from the source rig.
        targets: target name -> the same frames rendered from that target rig (the truth).
        focus_ids: semantic ids whose pixels in the true view get their own PSNR (``focus_psnr``).
    """
    from tqdm import tqdm

    results: dict[str, dict[str, dict[str, float]]] = {m: {} for m in synths}
    seconds = {m: 0.0 for m in synths}
    count = 0
    with tqdm(targets.items(), desc="nvs-eval", unit="target", disable=not progress) as bar:  # closed before any error line
        for tname, truths in bar:
            acc: dict[str, list[dict[str, float]]] = {m: [] for m in synths}
            for src, truth in zip(source_frames, truths):
                count += 1
                focus = _focus(truth, focus_ids)
                for m, synth in synths.items():
                    t0 = time.perf_counter()
                    out = _apply(synth, src, truth.rig)
                    seconds[m] += time.perf_counter() - t0
                    acc[m].append(nvs_metrics(out.images, truth.images, out.valid, out.depth, truth.depth, focus=focus))
            for m in synths:
                results[m][tname] = {k: float(np.nanmean([r[k] for r in acc[m]])) if any(not math.isnan(r[k]) for r in acc[m]) else math.nan
                                     for k in acc[m][0]}
    return results, {m: s / max(count, 1) for m, s in seconds.items()}


def _focus(frame, ids: Sequence[int]):
    import torch

    if not ids or frame.semantics is None:
        return None
    return torch.isin(frame.semantics, torch.as_tensor(list(ids), device=frame.semantics.device))


def vehicle_ids(classes: Sequence[str]) -> tuple[int, ...]:
    """Semantic ids (``Frame.semantics``: id ``k`` is ``classes[k - 1]``) of the vehicle classes."""
    return tuple(k + 1 for k, name in enumerate(classes) if str(name).startswith("vehicle"))


def _apply(synth, frame, rig):
    import torch

    if synth is None:
        valid = frame.valid if frame.valid is not None else torch.ones_like(frame.images[:, :1], dtype=torch.bool)
        return frame.replace(valid=valid)
    return synth.synthesize(frame, rig)


def _table(results, per_frame_s, fit_s) -> tuple[str, str]:
    cols = ["l1", "psnr", "ssim", "depth_l1", "focus_psnr", "coverage"]
    heads = ["Im. L1", "PSNR (dB)", "SSIM", "Depth L1 (m)", "Vehicle PSNR (dB)", "Coverage"]
    md = ["| Method | " + " | ".join(heads) + " | fit (s) | s / frame |", "|---" * (len(heads) + 3) + "|"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "target"] + cols)
    for m, per_target in results.items():
        mean = {c: float(np.nanmean([v[c] for v in per_target.values()])) if any(not math.isnan(v[c]) for v in per_target.values()) else math.nan for c in cols}
        cells = [("-" if math.isnan(mean[c]) else f"{mean[c]:.3f}" if not c.endswith("psnr") else f"{mean[c]:.2f}") for c in cols]
        md.append(f"| {m} | " + " | ".join(cells) + f" | {fit_s.get(m, 0.0):.0f} | {per_frame_s[m]:.3f} |")
        for t, v in per_target.items():
            w.writerow([m, t] + [f"{v[c]:.5f}" for c in cols])
    targets = list(next(iter(results.values())).keys())
    md += ["", "PSNR (dB) per target:", "", "| Method | " + " | ".join(targets) + " |", "|---" * (len(targets) + 1) + "|"]
    for m, per_target in results.items():
        md.append(f"| {m} | " + " | ".join(f"{per_target[t]['psnr']:.2f}" for t in targets) + " |")
    if any(not math.isnan(v["focus_psnr"]) for per_target in results.values() for v in per_target.values()):
        md += ["", "Vehicle PSNR (dB) per target:", "", "| Method | " + " | ".join(targets) + " |", "|---" * (len(targets) + 1) + "|"]
        for m, per_target in results.items():
            md.append(f"| {m} | " + " | ".join(f"{per_target[t]['focus_psnr']:.2f}" for t in targets) + " |")
    return "\n".join(md) + "\n", buf.getvalue()


def _grid(synths, frame, truths: Mapping[str, Any], camera: int = 0) -> bytes:
    """Rows: targets; columns: source, each method, true target view (invalid pixels dark)."""
    import cv2

    from vrkit.report.figures import png

    def tile(images, valid=None, label=""):
        img = images[camera].permute(1, 2, 0).clamp(0, 1).numpy()
        if valid is not None:
            img = img * (0.25 + 0.75 * valid[camera, 0].float().numpy()[..., None])
        img = np.ascontiguousarray((img * 255).astype(np.uint8))
        img = cv2.resize(img, (max(img.shape[1], 176), int(img.shape[0] * max(img.shape[1], 176) / img.shape[1])), interpolation=cv2.INTER_NEAREST)
        band = np.full((14, img.shape[1], 3), 255, np.uint8)
        cv2.putText(band, label[:28], (2, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        return np.concatenate([band, img], 0)

    rows = []
    for tname, truth in truths.items():
        cells = [tile(frame.images, label=f"source -> {tname}")]
        for m, synth in synths.items():
            out = _apply(synth, frame, truth.rig)
            cells.append(tile(out.images, out.valid, m))
        cells.append(tile(truth.images, label="true target view"))
        rows.append(np.concatenate([np.concatenate([c, np.full((c.shape[0], 3, 3), 255, np.uint8)], 1) for c in cells], 1))
    return png(np.concatenate(rows, 0))


def _depth_row(synths, frame, truth, camera: int = 0) -> bytes:
    """Depth pictures (inverse depth, near bright): true source depth, each method's rendered depth
    in the target view, true target depth; black where a method gives none."""
    import cv2

    from vrkit.report.figures import png

    def tile(depth, label):
        d = depth[camera, 0].float().numpy() if depth is not None else np.zeros(frame.images.shape[-2:], np.float32)
        inv = np.where(d > 0, np.clip(2.0 / np.maximum(d, 1e-3), 0, 1), 0.0)
        img = cv2.applyColorMap((inv * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)[..., ::-1]
        img = np.where((d > 0)[..., None], img, 0).astype(np.uint8)
        scale = max(1, 176 // img.shape[1])
        img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
        band = np.full((14, img.shape[1], 3), 255, np.uint8)
        cv2.putText(band, label[:28], (2, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        return np.concatenate([band, img], 0)

    cells = [tile(frame.depth, "source depth (true)")]
    for m, synth in synths.items():
        if synth is None:
            continue
        out = _apply(synth, frame, truth.rig)
        cells.append(tile(out.depth, m))
    cells.append(tile(truth.depth, "target depth (true)"))
    return png(np.concatenate([np.concatenate([c, np.full((c.shape[0], 3, 3), 255, np.uint8)], 1) for c in cells], 1))


def run(args: argparse.Namespace) -> int:
    import torch

    from vrkit.registry import get_plugin

    check_output_folder(args.out)  # before the fits, which take minutes
    methods = _methods(args.methods)
    size = parse_size(args.size)
    targets = {}
    for text in filter(None, (t.strip() for t in args.targets.split(";"))):
        targets[text] = parse_perturb(text)
    if not targets:
        raise ConfigError("expected at least one target rig", key="--targets")
    for flag in ("steps", "test_frames", "rows", "cols", "batch_size"):
        if getattr(args, flag) < 1:
            raise ConfigError(f"expected a positive integer, got {getattr(args, flag)}", key=f"--{flag.replace('_', '-')}")
    options = {"image_size": list(size)}
    if args.data == "procedural":
        options.update(scenes={"train": args.train_scenes, "test": args.test_scenes}, frames_per_scene=args.frames_per_scene, seed=args.seed)
    options.update(_yaml_options(args.option, "--option"))
    data = get_plugin("datasets", args.data)(**options)
    if not getattr(data, "renders_any_rig", False):
        raise ConfigError(f"data set {args.data!r} cannot render other rigs; nvs-eval needs the true target views", key="--data")
    splits = data.splits()
    test_split = "test" if "test" in splits else splits[-1]
    source = data.source_rig()
    test = data.frames(test_split)
    picks = np.unique(np.linspace(0, len(test) - 1, min(args.test_frames, len(test))).round().astype(int))
    source_frames = [test[int(i)] for i in picks]
    truth_frames = {}
    for name, deltas in targets.items():
        frames = data.frames(test_split, source.perturb(**deltas))
        truth_frames[name] = [frames[int(i)] for i in picks]

    synths: dict[str, Any] = {}
    fit_s: dict[str, float] = {}
    ws_extra = _yaml_options(args.ws_option, "--ws-option")
    trainer = {"max_steps": args.steps, "max_epochs": -1, "accelerator": args.accelerator, "devices": 1, "logger": False,
               "enable_checkpointing": False, "enable_progress_bar": True, "enable_model_summary": False}
    train = None
    for m in methods:
        plugin, opts = METHODS[m]
        if plugin is None:
            synths[m] = None
            continue
        if plugin == "worldsheet":
            opts = {**opts, "rows": args.rows, "cols": args.cols, "lr": args.lr, "batch_size": args.batch_size, **ws_extra}
        torch.manual_seed(args.seed)
        synth = get_plugin("synthesizers", plugin)(**opts)
        if getattr(synth, "requires_fit", False):
            train = train if train is not None else data.frames("train")
            t0 = time.perf_counter()
            synth.fit(train, trainer=dict(trainer))
            fit_s[m] = time.perf_counter() - t0
        synths[m] = synth

    results, per_frame = evaluate(synths, source_frames, truth_frames, focus_ids=vehicle_ids(getattr(data, "semantic_classes", ())))
    md, table_csv = _table(results, per_frame, fit_s)
    out = Path(args.out)
    header = (f"NVS on {args.data} {test_split} ({len(source_frames)} frames x {len(targets)} targets, {size[0]}x{size[1]}); "
              f"Worldsheet {args.rows}x{args.cols} lattice, {args.steps} steps of batch {args.batch_size}\n\n")
    atomic_write_text(out / "nvs_table.md", header + md)
    atomic_write_text(out / "nvs_table.csv", table_csv)
    atomic_write_text(out / "nvs_results.json", json.dumps({"results": results, "seconds_per_frame": per_frame, "fit_seconds": fit_s,
                                                            "targets": list(targets), "frames": [f.token for f in source_frames]}, indent=1))
    shown = {k: truth_frames[k][len(picks) // 2] for k in list(targets)[:4]}
    middle = source_frames[len(picks) // 2]
    atomic_write_bytes(out / "nvs_grid.png", _grid(synths, middle, shown))
    atomic_write_bytes(out / "nvs_depth.png", _depth_row(synths, middle, next(iter(shown.values()))))
    print(header + md)
    print(f"wrote {out / 'nvs_table.md'}, nvs_table.csv, nvs_results.json, nvs_grid.png, nvs_depth.png")
    return 0
