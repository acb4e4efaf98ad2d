"""``vrkit rig``: inspect rigs (presets or YAML files), optionally perturbed.

    vrkit rig show nuscenes_front --perturb pitch=10,height=0.2
    vrkit rig show my_rig.yaml --json
    vrkit rig list
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from vrkit.errors import ConfigError
from vrkit.rig._parse import delta_name
from vrkit.rig import PRESET_NAMES, FThetaModel, RigSpec, deltas_to_code, load_rig, preset
from vrkit.rig.camera import image_size_problem


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser("rig", help="show camera rigs (presets or rig YAML files)", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    actions = parser.add_subparsers(dest="rig_command", metavar="ACTION", required=True)
    show = actions.add_parser("show", help="print a rig's cameras: model, size, intrinsics, pose")
    show.add_argument("rig", metavar="NAME_OR_FILE", help=f"a preset ({', '.join(PRESET_NAMES)}) or a rig YAML file")
    show.add_argument("--perturb", metavar="K=V,...", default="",
                      help="deltas applied to every camera, degrees and metres: yaw, pitch, roll, height, depth, lateral")
    show.add_argument("--resize", metavar="WxH", default="", help="resize every camera, e.g. 352x198")
    show.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    actions.add_parser("list", help="list the preset rigs")
    return parser


def run(args: argparse.Namespace) -> int:
    if args.rig_command == "list":
        for name in PRESET_NAMES:
            rig = preset(name)
            print(f"{name:24s} {len(rig.cameras)} camera(s): {', '.join(rig.camera_names)}")
        return 0
    rig = load_rig(args.rig, key="NAME_OR_FILE")
    if args.resize:
        w, h = parse_size(args.resize, "--resize")
        rig = rig.resized(w, h)
    if args.perturb:
        rig = rig.perturb(**parse_perturb(args.perturb))
    if args.json:
        print(json.dumps(rig_summary(rig)))
    else:
        print(format_table(rig))
    return 0


def parse_perturb(text: str) -> dict[str, float]:
    """``"pitch=10,height=0.2"`` (degrees, metres) -> code-unit deltas; ConfigError on bad input."""
    values: dict[str, Any] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, sep, value = item.partition("=")
        name = name.strip()
        delta_name(name, file=None, key="--perturb")
        if not sep:
            raise ConfigError(f"expected NAME=VALUE, got {item!r}", key="--perturb")
        if name in values:
            raise ConfigError(f"{name} given twice", key="--perturb")
        try:
            values[name] = float(value)
        except ValueError:
            raise ConfigError(f"{name}: expected a number, got {value.strip()!r}", key="--perturb") from None
    return deltas_to_code(values, key="--perturb")


def parse_size(text: str, flag: str = "--size") -> tuple[int, int]:
    """``WxH`` -> ``(W, H)``; errors name ``flag``, the option the user typed."""
    w, sep, h = text.lower().partition("x")
    try:
        size = int(w), int(h)
    except ValueError:
        size = (0, 0)
    if not sep or min(size) <= 0:
        raise ConfigError(f"expected WIDTHxHEIGHT with positive integers, got {text!r}", key=flag)
    problem = image_size_problem(*size)
    if problem:  # refused before anything is allocated
        raise ConfigError(f"{size[0]}x{size[1]} is {problem}", key=flag)
    return size


def rig_summary(rig: RigSpec) -> dict[str, Any]:
    """The ``--json`` object: name and, per camera, model, size, intrinsics and ``sensor_to_ego``."""
    cameras = []
    for cam in rig.cameras:
        intrinsics = cam.model.to_dict() if isinstance(cam.model, FThetaModel) else cam.intrinsics.tolist()
        cameras.append(
            {
                "name": cam.name,
                "model": cam.model.kind,
                "width": cam.width,
                "height": cam.height,
                "intrinsics": intrinsics,
                "sensor_to_ego": cam.sensor_to_ego.tolist(),
            }
        )
    return {"name": rig.name, "cameras": cameras}


def format_table(rig: RigSpec) -> str:
    lines = [f"rig {rig.name}: {len(rig.cameras)} camera(s)"]
    if rig.deltas:
        lines[0] += "; deltas " + ", ".join(
            f"{k} {math.degrees(v):+g} deg" if k in ("yaw", "pitch", "roll") else f"{k} {v:+g} m" for k, v in rig.deltas.items()
        )
    header = f"{'camera':16s} {'model':8s} {'size':>10s}  {'intrinsics':44s} {'position x, y, z (m)':>24s}  {'yaw, pitch, roll (deg)':>24s}"
    lines += [header, "-" * len(header)]
    for cam in rig.cameras:
        m = cam.model
        if isinstance(m, FThetaModel):
            intr = f"c=({m.cx:.1f}, {m.cy:.1f}) fov={math.degrees(m.max_fov):.1f} poly[{len(m.bw_poly)}]"
        else:
            intr = f"f=({m.fx:.1f}, {m.fy:.1f}) c=({m.cx:.1f}, {m.cy:.1f})"
        x, y, z = cam.position
        angles = ", ".join(f"{math.degrees(a):+.2f}" for a in cam.yaw_pitch_roll)
        size = f"{cam.width}x{cam.height}"
        lines.append(f"{cam.name:16s} {m.kind:8s} {size:>10s}  {intr:44s} {f'{x:.3f}, {y:.3f}, {z:.3f}':>24s}  {angles:>24s}")
    return "\n".join(lines)
