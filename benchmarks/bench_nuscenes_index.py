"""Opening a nuScenes-format data set of 10,000 key frames: vrkit's index against reading the JSON.

A generated data set in the shape of nuScenes' (250 scenes of 40 key frames, CAM_FRONT and
LIDAR_TOP per key frame, 10 annotated objects per frame, one ego pose per sample_data) is written
as the thirteen tables; only the first frame's files exist, since opening reads none (images
decode lazily). The baseline is the least any reader must do: ``json.load`` every table once.
Measured in this process: that baseline, ``NuScenesAdapter(...)`` plus ``frames()`` of every
split (tables read once, token indexes, scene chains, token checks), and reading frame 0.

Run: ``.venv/bin/python benchmarks/bench_nuscenes_index.py [--samples 10000] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from vrkit_nuscenes import TABLE_NAMES, NuScenesAdapter

VERSION = "v1.0-bench"


def generate(root: Path, samples: int, per_scene: int = 40, objects: int = 10) -> None:
    rng = np.random.default_rng(0)
    rows = {name: [] for name in TABLE_NAMES}
    rows["visibility"] = [{"token": t, "level": lv, "description": ""} for t, lv in zip("1234", ("v0-40", "v40-60", "v60-80", "v80-100"))]
    rows["category"] = [{"token": "cat", "name": "vehicle.car", "description": ""}]
    rows["sensor"] = [{"token": "s_cam", "channel": "CAM_FRONT", "modality": "camera"}, {"token": "s_lidar", "channel": "LIDAR_TOP", "modality": "lidar"}]
    rows["calibrated_sensor"] = [
        {"token": "c_cam", "sensor_token": "s_cam", "translation": [1.7, 0.0, 1.5], "rotation": [0.5, -0.5, 0.5, -0.5],
         "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]},
        {"token": "c_lidar", "sensor_token": "s_lidar", "translation": [0.9, 0.0, 1.8], "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": []},
    ]
    n_scenes = -(-samples // per_scene)
    k = 0
    for s in range(n_scenes):
        log = {"token": f"log{s}", "logfile": f"log{s}", "vehicle": "bench", "date_captured": "", "location": "bench"}
        rows["log"].append(log)
        scene_samples = [f"sa{k + i}" for i in range(min(per_scene, samples - k))]
        rows["scene"].append({"token": f"sc{s}", "name": f"scene-{s:04d}", "description": "", "log_token": log["token"],
                              "nbr_samples": len(scene_samples), "first_sample_token": scene_samples[0], "last_sample_token": scene_samples[-1]})
        instances = [f"in{s}_{o}" for o in range(objects)]
        for o, tok in enumerate(instances):
            rows["instance"].append({"token": tok, "category_token": "cat", "nbr_annotations": len(scene_samples),
                                     "first_annotation_token": f"an{k}_{o}", "last_annotation_token": f"an{k + len(scene_samples) - 1}_{o}"})
        for i, tok in enumerate(scene_samples):
            ts = 1_500_000_000_000_000 + (k + i) * 500_000
            rows["sample"].append({"token": tok, "timestamp": ts, "scene_token": f"sc{s}",
                                   "prev": scene_samples[i - 1] if i else "", "next": scene_samples[i + 1] if i + 1 < len(scene_samples) else ""})
            for channel, calib, ext in (("CAM_FRONT", "c_cam", "jpg"), ("LIDAR_TOP", "c_lidar", "pcd.bin")):
                sd = f"sd{k + i}_{channel}"
                rows["ego_pose"].append({"token": sd, "translation": [float(k + i), 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0], "timestamp": ts})
                rows["sample_data"].append({"token": sd, "sample_token": tok, "ego_pose_token": sd, "calibrated_sensor_token": calib,
                                            "timestamp": ts, "fileformat": ext, "is_key_frame": True, "height": 900 if ext == "jpg" else 0,
                                            "width": 1600 if ext == "jpg" else 0, "filename": f"samples/{channel}/{sd}.{ext}", "prev": "", "next": ""})
            centres = rng.uniform(-40, 40, size=(objects, 2))
            for o in range(objects):
                rows["sample_annotation"].append({
                    "token": f"an{k + i}_{o}", "sample_token": tok, "instance_token": instances[o], "attribute_tokens": [],
                    "visibility_token": "4", "translation": [float(k + i + centres[o, 0]), float(centres[o, 1]), 0.8],
                    "size": [1.9, 4.5, 1.6], "rotation": [1.0, 0.0, 0.0, 0.0], "num_lidar_pts": 1, "num_radar_pts": 0,
                    "prev": f"an{k + i - 1}_{o}" if i else "", "next": f"an{k + i + 1}_{o}" if i + 1 < len(scene_samples) else ""})
        k += len(scene_samples)
    rows["map"] = [{"token": "map", "log_tokens": [l["token"] for l in rows["log"]], "category": "semantic_prior", "filename": "maps/m.png"}]  # noqa: E741
    (root / VERSION).mkdir(parents=True)
    for name in TABLE_NAMES:
        (root / VERSION / f"{name}.json").write_text(json.dumps(rows[name]))
    # Files of the first frame only: nothing else is opened before a frame is read.
    (root / "samples/CAM_FRONT").mkdir(parents=True)
    (root / "samples/LIDAR_TOP").mkdir(parents=True)
    cv2.imwrite(str(root / "samples/CAM_FRONT/sd0_CAM_FRONT.jpg"), rng.integers(0, 255, (900, 1600, 3), dtype=np.uint8))
    rng.normal(size=(30000, 5)).astype(np.float32).tofile(root / "samples/LIDAR_TOP/sd0_LIDAR_TOP.pcd.bin")


def _time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        generate(root, args.samples)
        print(f"generated {args.samples} key frames in {time.perf_counter() - t0:.1f} s "
              f"({sum(p.stat().st_size for p in (root / VERSION).iterdir()) / 1e6:.0f} MB of tables)")

        def baseline():
            return {n: json.loads((root / VERSION / f"{n}.json").read_bytes()) for n in TABLE_NAMES}

        def open_all():
            data = NuScenesAdapter(root, version=VERSION)
            return data, sum(len(data.frames(s)) for s in data.splits())

        t_json, _ = _time(baseline, args.repeats)
        t_open, (data, n) = _time(open_all, args.repeats)
        assert n == args.samples, n
        frames = data.frames(data.splits()[0])
        t_read, frame = _time(lambda: frames[0], args.repeats)
        print(f"json.load of the 13 tables (baseline): {t_json:.2f} s")
        print(f"NuScenesAdapter open + frames() of every split: {t_open:.2f} s for {n} frames "
              f"= {t_open / t_json:.2f}x the baseline")
        print(f"read frame 0 (1600x900 JPEG, 30k lidar points, {len(frame.boxes)} boxes): {t_read * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
