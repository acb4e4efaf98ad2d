"""``vrkit render``: render a scene for a rig and write images, depth, semantics, BEV labels, JSON.

    vrkit render procedural:town=3 --rig nuscenes_front --size 352x198 --out renders/
    vrkit render my_export.usd --rig my_rig.yaml --perturb pitch=-5,height=0.3 --frames 0:20 --out out/

SCENE is a USD file or ``procedural:KEY=VALUE,...`` with keys ``town`` (town seed), ``scene``
(traffic seed), ``frames``, ``blocks``, ``fps``. Each frame gets a folder with, per camera,
``<cam>_rgb.png``, ``<cam>_depth.png`` (uint16 millimetres, 0 = none), ``<cam>_semantic.png``
(class ids), plus ``bev.png`` (vehicle cells) and ``frame.json`` (calibration, ego pose, the class
names of the semantic ids, boxes).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from vrkit.cache import atomic_write_bytes, atomic_write_text
from vrkit.cli import check_output_folder, parse_frames
from vrkit.cli.rig import parse_perturb, parse_size
from vrkit.errors import ConfigError
from vrkit.registry import get_plugin


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser("render", help="render a USD or procedural scene for a rig", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scene", metavar="SCENE", help="a USD file, or procedural:town=N[,scene=S,frames=F,blocks=B]")
    parser.add_argument("--rig", default=None, help="a rig preset or rig YAML (default: the scene's own cameras / nuscenes_front)")
    parser.add_argument("--size", metavar="WxH", default="", help="resize every camera, e.g. 352x198")
    parser.add_argument("--perturb", metavar="K=V,...", default="", help="rig deltas in degrees and metres: yaw, pitch, roll, height, depth, lateral")
    parser.add_argument("--frames", metavar="A:B", default="", help="which frames to render (Python slice syntax)")
    parser.add_argument("--no-lidar", action="store_true", help="skip the lidar simulation")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    return parser


def _procedural(text: str, rig_arg, size, lidar: bool):
    names = {"town": "town_seed", "scene": "scene_seed", "frames": "frames", "blocks": "blocks", "fps": "fps"}
    spec = {"town_seed": 1, "scene_seed": 0}
    for item in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            raise ConfigError(f"expected procedural:town=N[,scene=S,frames=F,blocks=B,fps=R], got {item!r}", key="SCENE")
        try:
            spec[names[key]] = float(value) if key == "fps" else int(value)
        except ValueError:
            raise ConfigError(f"{key} must be a number, got {value!r}", key="SCENE") from None
        if key in ("frames", "blocks", "fps") and not spec[names[key]] > 0:
            raise ConfigError(f"{key} must be positive, got {value!r}", key="SCENE")
    kw = {"rig": rig_arg or "nuscenes_front", "lidar": lidar}
    if size:
        kw["image_size"] = size
    world = get_plugin("datasets", "procedural")(**kw)
    return world, lambda rig: world.scene_frames(spec, rig), getattr(world, "semantic_classes", ())


def _usd(path: str, rig_arg, size, lidar: bool):
    data = get_plugin("datasets", "usd")(path=path, split="test", rig=rig_arg, lidar=lidar, camera_width=size[0] if size else 352)
    return data, lambda rig: data.frames("test", rig), data.semantic_classes


def run(args: argparse.Namespace) -> int:
    import cv2
    from tqdm import tqdm

    from vrkit.data.bev import BEVGrid

    check_output_folder(args.out)
    size = parse_size(args.size) if args.size else None
    if args.scene.startswith("procedural:"):
        data, frames_for, classes = _procedural(args.scene[len("procedural:"):], args.rig, size, not args.no_lidar)
    else:
        if not Path(args.scene).is_file():
            raise ConfigError(f"scene file not found: {args.scene}", key="SCENE")
        data, frames_for, classes = _usd(args.scene, args.rig, size, not args.no_lidar)
    rig = data.source_rig()
    if size and (rig.cameras[0].width, rig.cameras[0].height) != size:
        rig = rig.resized(*size)
    if args.perturb:
        rig = rig.perturb(**parse_perturb(args.perturb))
    frames = frames_for(rig)
    indices = parse_frames(args.frames, len(frames))
    if len(indices) == 0:
        raise ConfigError("the scene has no frames", key="SCENE")
    grid = BEVGrid()
    out = Path(args.out)
    # A context manager: a failing frame closes the bar first, so the error gets a line of its own.
    with tqdm(indices, desc="render", unit="frame") as bar:
        for k in bar:
            f = frames[k]
            folder = out / f"{k:04d}"
            for c, cam in enumerate(f.rig.cameras):
                rgb = (f.images[c].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)[..., ::-1]
                atomic_write_bytes(folder / f"{cam.name}_rgb.png", cv2.imencode(".png", rgb)[1].tobytes())
                depth = np.clip(f.depth[c, 0].numpy() * 1000 + 0.5, 0, 65535).astype(np.uint16)
                atomic_write_bytes(folder / f"{cam.name}_depth.png", cv2.imencode(".png", depth)[1].tobytes())
                sem = np.clip(f.semantics[c, 0].numpy(), 0, 255).astype(np.uint8)
                atomic_write_bytes(folder / f"{cam.name}_semantic.png", cv2.imencode(".png", sem)[1].tobytes())
            bev = grid.rasterize(f.boxes, min_visibility=0.0)[0].numpy()
            # Pictures show forward up, left left: row = -x, column = -y.
            atomic_write_bytes(folder / "bev.png", cv2.imencode(".png", (bev[::-1, ::-1] * 255).astype(np.uint8))[1].tobytes())
            info = {
                "token": f.token,
                "timestamp": f.timestamp,
                "rig": f.rig.to_dict(),
                "ego_pose": f.ego_pose.tolist(),
                "semantic_classes": list(classes),
                "bev_grid": grid.to_dict(),
                "boxes": [
                    {"category": cat, "instance": int(i), "center": c.tolist(), "size": s.tolist(),
                     "yaw_deg": math.degrees(float(y)), "visibility": float(v)}
                    for cat, i, c, s, y, v in zip(f.boxes.category, f.boxes.instance, f.boxes.center, f.boxes.size, f.boxes.yaw, f.boxes.visibility)
                ],
            }
            atomic_write_text(folder / "frame.json", json.dumps(info, indent=1))
    print(f"wrote {len(indices)} frame(s) of rig {rig.name} to {out}")
    return 0
