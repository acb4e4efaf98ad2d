"""Load a vrkit nuScenes export with the official nuscenes-devkit and compare it with vrkit.

Standalone: needs only nuscenes-devkit 1.2.0 (and its numpy < 2), not vrkit, so it runs in a
throw-away environment (``.ci/devkit_check.sh``).

    python tests/devkit/check_devkit.py EXPORT_DIR [EXPECTED_JSON] [--version v1.0-vrkit]

EXPECTED_JSON (default ``EXPORT_DIR.expected.json``, written by ``make_export.py``) holds, per
camera sample_data token, vrkit's intrinsics, ego pose and boxes in the camera frame. The devkit
must load every table and the map, and for every camera key frame ``get_sample_data`` (with
``BoxVisibility.NONE``: nothing filtered) must give the same boxes, the same ``K`` and the same
ego pose; LIDAR_TOP files must load with the expected number of points. Exit status 0 on success,
1 with one line per mismatch otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility
from pyquaternion import Quaternion

ATOL = 1e-6


def pose(row: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Quaternion(row["rotation"]).rotation_matrix
    T[:3, 3] = row["translation"]
    return T


def check(root: Path, expected: dict, version: str) -> list[str]:
    nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
    problems = []
    cameras = [sd for sd in nusc.sample_data if sd["sensor_modality"] == "camera" and sd["is_key_frame"]]
    if len(cameras) != len(expected):
        problems.append(f"devkit sees {len(cameras)} camera key frames, vrkit {len(expected)}")
    for sd in cameras:
        want = expected.get(sd["token"])
        if want is None:
            problems.append(f"sample_data {sd['token']}: not in vrkit's frames")
            continue
        sample = nusc.get("sample", sd["sample_token"])
        if sample["data"].get(sd["channel"]) != sd["token"]:
            problems.append(f"sample {sample['token']}: data[{sd['channel']}] is not its key frame {sd['token']}")
        _, boxes, K = nusc.get_sample_data(sd["token"], box_vis_level=BoxVisibility.NONE)
        if K is None or not np.allclose(K, want["K"], atol=ATOL):
            problems.append(f"sample_data {sd['token']}: K {None if K is None else np.asarray(K).tolist()} != vrkit {want['K']}")
        ego = pose(nusc.get("ego_pose", sd["ego_pose_token"]))
        if not np.allclose(ego, want["ego_pose"], atol=ATOL):
            problems.append(f"sample_data {sd['token']}: ego pose differs from vrkit's")
        if len(boxes) != len(want["boxes"]):
            problems.append(f"sample_data {sd['token']}: devkit has {len(boxes)} boxes, vrkit {len(want['boxes'])}")
            continue
        for box, ref in zip(boxes, want["boxes"]):
            corners = box.corners().T  # [8, 3]; the devkit orders corners differently: compare as sets
            mine = np.asarray(ref["corners"])
            gap = np.abs(corners[:, None, :] - mine[None]).max(-1).min(1).max()
            same = (
                box.name == ref["name"]
                and np.allclose(box.center, ref["center"], atol=ATOL)
                and np.allclose(box.wlh, ref["wlh"], atol=ATOL)
                and np.allclose(box.orientation.rotation_matrix, Quaternion(ref["rotation"]).rotation_matrix, atol=ATOL)
                and gap < ATOL
            )
            if not same:
                problems.append(f"sample_data {sd['token']}: box {box.token} ({box.name}) differs from vrkit's {ref['name']} at {ref['center']}")
        lidar_token = sample["data"].get("LIDAR_TOP")
        if bool(lidar_token) != (want["lidar_points"] is not None):
            problems.append(f"sample {sample['token']}: devkit LIDAR_TOP key frame {lidar_token!r}, vrkit lidar points {want['lidar_points']}")
        elif lidar_token:
            cloud = LidarPointCloud.from_file(nusc.get_sample_data_path(lidar_token))
            if cloud.points.shape[1] != want["lidar_points"]:
                problems.append(f"sample_data {lidar_token}: {cloud.points.shape[1]} lidar points, vrkit {want['lidar_points']}")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("export", type=Path)
    parser.add_argument("expected", type=Path, nargs="?")
    parser.add_argument("--version", default="v1.0-vrkit")
    args = parser.parse_args(argv)
    expected_path = args.expected or args.export.parent / f"{args.export.name}.expected.json"
    expected = json.loads(expected_path.read_text())
    problems = check(args.export, expected, args.version)
    for p in problems:
        print(f"devkit check: {p}", file=sys.stderr)
    n_boxes = sum(len(v["boxes"]) for v in expected.values())
    if not problems:
        print(f"devkit check: OK: {len(expected)} camera key frames, {n_boxes} boxes match nuscenes-devkit")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
