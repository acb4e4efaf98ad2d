"""Opening a nuScenes-format data set of 10,000 key frames: vrkit's index against reading the JSON.

A generated data set in the shape of nuScenes' (scenes of 40 key frames, ``--cameras`` cameras
and LIDAR_TOP per key frame, ``--objects`` annotated objects per frame, one ego pose per
sample_data, ``--sweeps`` non-key-frame sample_data rows per key frame, a ``splits.json`` of
train/val scenes in nuScenes' 700/150 proportion) is written as the thirteen tables; only the
first frame's files exist, since opening reads none (images decode lazily). The baseline is the
least any reader must do: ``json.load`` every table once. Measured in this process: that
baseline, ``NuScenesAdapter(...)`` plus ``frames()`` of every split (tables read once, token
indexes, scene chains, token checks) with its peak memory, reading frame 0, and building the
plan of a recipe on the data (``recipes/nuscenes_pitch_sweep.yaml`` pointed at it: ``load_recipe``
+ ``build_plan``, which read no table) beside ``vrkit run ... --plan`` as a command (its Python
start-up included).

``--nuscenes`` sizes it as the full nuScenes v1.0-trainval: 34,149 key frames (850 scenes), six
cameras, 34 annotations per key frame (1.17 M rows). The real table also holds about 2.4 M
sweep rows of sample_data and ego_pose (``--sweeps 70`` generates them; several GB of memory).

Run: ``.venv/bin/python benchmarks/bench_nuscenes_index.py [--samples 10000] [--repeats 3]
[--cameras 1] [--objects 10] [--sweeps 0] [--nuscenes]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from vrkit_nuscenes import TABLE_NAMES, NuScenesAdapter

VERSION = "v1.0-bench"
CHANNELS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "nuscenes_pitch_sweep.yaml"


def generate(root: Path, samples: int, per_scene: int = 40, objects: int = 10, cameras: int = 1, sweeps: int = 0) -> None:
    rng = np.random.default_rng(0)
    rows = {name: [] for name in TABLE_NAMES}
    rows["visibility"] = [{"token": t, "level": lv, "description": ""} for t, lv in zip("1234", ("v0-40", "v40-60", "v60-80", "v80-100"))]
    rows["category"] = [{"token": "cat", "name": "vehicle.car", "description": ""}]
    channels = CHANNELS[:cameras]
    rows["sensor"] = [{"token": f"s_{c}", "channel": c, "modality": "camera"} for c in channels] + [
        {"token": "s_lidar", "channel": "LIDAR_TOP", "modality": "lidar"}]
    # Every camera with the front camera's calibration: the index's work does not depend on the numbers.
    rows["calibrated_sensor"] = [
        {"token": f"c_{c}", "sensor_token": f"s_{c}", "translation": [1.7, 0.0, 1.5], "rotation": [0.5, -0.5, 0.5, -0.5],
         "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]} for c in channels] + [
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
            sensors = [(c, f"c_{c}", "jpg") for c in channels] + [("LIDAR_TOP", "c_lidar", "pcd.bin")]
            for channel, calib, ext in sensors:
                sd = f"sd{k + i}_{channel}"
                rows["ego_pose"].append({"token": sd, "translation": [float(k + i), 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0], "timestamp": ts})
                rows["sample_data"].append({"token": sd, "sample_token": tok, "ego_pose_token": sd, "calibrated_sensor_token": calib,
                                            "timestamp": ts, "fileformat": ext, "is_key_frame": True, "height": 900 if ext == "jpg" else 0,
                                            "width": 1600 if ext == "jpg" else 0, "filename": f"samples/{channel}/{sd}.{ext}", "prev": "", "next": ""})
            for j in range(sweeps):  # non-key-frame rows (camera and lidar sweeps), as the real table holds
                channel, calib, ext = sensors[j % len(sensors)]
                sd = f"sw{k + i}_{j}"
                rows["ego_pose"].append({"token": sd, "translation": [float(k + i), 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0], "timestamp": ts + j + 1})
                rows["sample_data"].append({"token": sd, "sample_token": tok, "ego_pose_token": sd, "calibrated_sensor_token": calib,
                                            "timestamp": ts + j + 1, "fileformat": ext, "is_key_frame": False, "height": 900 if ext == "jpg" else 0,
                                            "width": 1600 if ext == "jpg" else 0, "filename": f"sweeps/{channel}/{sd}.{ext}", "prev": "", "next": ""})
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
    # nuScenes' own proportion: 700 train and 150 val scenes of 850.
    names = [sc["name"] for sc in rows["scene"]]
    n_train = max(1, round(len(names) * 700 / 850)) if len(names) > 1 else 1
    (root / VERSION / "splits.json").write_text(json.dumps({"train": names[:n_train], "val": names[n_train:] or names[:1]}))
    # Files of the first frame only: nothing else is opened before a frame is read.
    for channel in channels:
        (root / "samples" / channel).mkdir(parents=True)
        cv2.imwrite(str(root / f"samples/{channel}/sd0_{channel}.jpg"), rng.integers(0, 255, (900, 1600, 3), dtype=np.uint8))
    (root / "samples/LIDAR_TOP").mkdir(parents=True)
    rng.normal(size=(30000, 5)).astype(np.float32).tofile(root / "samples/LIDAR_TOP/sd0_LIDAR_TOP.pcd.bin")


def _time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def plan_overrides(root: Path) -> list[str]:
    return [f"data.options.root={root}", f"data.options.version={VERSION}", "outputs.plots=false"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cameras", type=int, default=1, choices=range(1, 7), help="camera channels per key frame")
    parser.add_argument("--objects", type=int, default=10, help="annotations per key frame")
    parser.add_argument("--sweeps", type=int, default=0, help="non-key-frame sample_data rows per key frame")
    parser.add_argument("--nuscenes", action="store_true", help="the full v1.0-trainval's shape: 34149 samples, 6 cameras, 34 objects")
    args = parser.parse_args()
    if args.nuscenes:
        args.samples, args.cameras, args.objects = 34_149, 6, 34
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_scaling import Peak

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        generate(root, args.samples, cameras=args.cameras, objects=args.objects, sweeps=args.sweeps)
        sizes = {p.stem: p.stat().st_size for p in (root / VERSION).iterdir()}
        print(f"generated {args.samples} key frames ({args.cameras} camera(s), {args.objects} objects each, {args.sweeps} sweep rows "
              f"each) in {time.perf_counter() - t0:.1f} s ({sum(sizes.values()) / 1e6:.0f} MB of tables, sample_data "
              f"{sizes['sample_data'] / 1e6:.0f} MB, sample_annotation {sizes['sample_annotation'] / 1e6:.0f} MB)")

        def baseline():
            return {n: json.loads((root / VERSION / f"{n}.json").read_bytes()) for n in TABLE_NAMES}

        def open_all():
            data = NuScenesAdapter(root, version=VERSION, cameras=CHANNELS[:args.cameras])
            return data, sum(len(data.frames(s)) for s in data.splits())

        t_json, _ = _time(baseline, args.repeats)
        with Peak() as peak:
            t_open, (data, n) = _time(open_all, args.repeats)
        assert n == args.samples, n
        frames = data.frames(data.splits()[0])
        t_read, frame = _time(lambda: frames[0], args.repeats)
        print(f"json.load of the 13 tables (baseline): {t_json:.2f} s")
        print(f"NuScenesAdapter open + frames() of every split: {t_open:.2f} s for {n} frames "
              f"= {t_open / t_json:.2f}x the baseline; peak memory {peak.mb:.0f} MB above the process before it"
              if peak.mb is not None else f"NuScenesAdapter open + frames() of every split: {t_open:.2f} s for {n} frames "
              f"= {t_open / t_json:.2f}x the baseline")
        print(f"read frame 0 ({args.cameras} x 1600x900 JPEG, 30k lidar points, {len(frame.boxes)} boxes): {t_read * 1e3:.0f} ms")
        del data, frames, frame

        from vrkit.recipes import build_plan, load_recipe

        def plan():
            return build_plan(load_recipe(str(RECIPE), plan_overrides(root)))

        t_plan, built = _time(plan, args.repeats)
        cmd = [str(Path(sys.executable).with_name("vrkit")), "run", str(RECIPE), "--plan"]
        for o in plan_overrides(root):
            cmd += ["--set", o]
        t_cli, res = _time(lambda: subprocess.run(cmd, capture_output=True, text=True), 1)
        cli = f"{t_cli:.2f} s" if res.returncode == 0 else f"failed (exit {res.returncode}: {res.stderr.strip().splitlines()[-1:]})"
        print(f"plan of {RECIPE.name} on it ({len(built)} stages): load_recipe + build_plan {t_plan * 1e3:.0f} ms (reads no table); "
              f"`vrkit run ... --plan` as a command: {cli} (Python start-up and imports included); a run then opens the "
              f"data once (the line above) before its first stage")


if __name__ == "__main__":
    main()
