"""Export a small nuScenes-format data set with vrkit and write what vrkit reads back from it.

Run with vrkit's own environment; ``check_devkit.py`` then loads the export with the official
nuscenes-devkit (in a throw-away environment, as the devkit needs numpy < 2) and compares.

    python tests/devkit/make_export.py OUT_DIR              # writes OUT_DIR and OUT_DIR.expected.json
    python tests/devkit/make_export.py --existing OUT_DIR   # an export made otherwise (vrkit export ...)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vrkit.geometry.transforms import make_transform, matrix_to_quaternion, rotation_z
from vrkit.testing.boring import BoringDataset
from vrkit_nuscenes import NuScenesAdapter, export_nuscenes, load_tables
from vrkit_nuscenes.example import with_lidar

VERSION = "v1.0-vrkit"


def frames() -> dict:
    """Two cameras, lidar, and ego poses turned and moved in the world (so frame chains matter)."""
    data = BoringDataset(num_frames=3, preset="nuscenes_6cam", cameras=2, width=64, height=36, cars=4)
    out = {}
    for split in data.splits():
        out[split] = []
        for k, f in enumerate(data.frames(split)):
            pose = make_transform(rotation_z(0.4 + 0.3 * k), np.array([310.0 + 2 * k, 1200.0 - k, 0.0]))
            out[split].append(with_lidar(f).replace(ego_pose=pose))
    return out


def expected(root: Path) -> dict:
    """Per camera sample_data token: K, the ego pose and vrkit's boxes in that camera's frame."""
    tables = load_tables(root / VERSION)
    cameras = sorted(s["channel"] for s in tables.rows["sensor"] if s["modality"] == "camera")
    has_lidar = any(s["channel"] == "LIDAR_TOP" for s in tables.rows["sensor"])
    data = NuScenesAdapter(root, version=VERSION, cameras=cameras, ego_frame="lidar" if has_lidar else "camera")
    keyframes = {(sd["sample_token"], data._channel[sd["calibrated_sensor_token"]]): sd["token"] for sd in tables.rows["sample_data"]}
    out = {}
    for split in data.splits():
        for frame in data.frames(split):
            for cam in frame.rig.cameras:
                boxes = frame.boxes.transform(cam.ego_to_sensor)
                out[keyframes[(frame.token, cam.name)]] = {
                    "channel": cam.name,
                    "K": cam.intrinsics.tolist(),
                    "ego_pose": frame.ego_pose.tolist(),
                    "lidar_points": None if frame.lidar_points is None else int(len(frame.lidar_points)),
                    "boxes": [
                        {
                            "name": boxes.category[m],
                            "center": boxes.center[m].tolist(),
                            "wlh": [float(boxes.size[m, 1]), float(boxes.size[m, 0]), float(boxes.size[m, 2])],
                            "rotation": matrix_to_quaternion(boxes.rotation[m].numpy()).tolist(),
                            "corners": boxes.corners()[m].tolist(),
                        }
                        for m in range(len(boxes))
                    ],
                }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--existing", action="store_true", help="only write the expectations of an existing export")
    args = parser.parse_args(argv)
    if not args.existing:
        export_nuscenes(frames(), args.out, version=VERSION, overwrite=True)
    (args.out.parent / f"{args.out.name}.expected.json").write_text(json.dumps(expected(args.out)))
    print(f"wrote {args.out.name}.expected.json for {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
