"""Write vrkit frames as a nuScenes v1.0 data set that nuscenes-devkit and its users can load.

Layout (under ``out``)::

    <version>/{category,attribute,visibility,instance,sensor,calibrated_sensor,ego_pose,log,
               scene,sample,sample_data,sample_annotation,map}.json, splits.json
    samples/<CHANNEL>/<log>__<CHANNEL>__<timestamp>.jpg    one per camera and frame
    samples/LIDAR_TOP/<log>__LIDAR_TOP__<timestamp>.pcd.bin   where the frame has lidar points
    maps/vrkit_blank.png                                   the (blank) mask of the one map

Convention:
    One scene (and one log, whose ``vehicle`` is the rig's name) per ``Frame.scene`` of a split,
    frames in sequence order, every frame a key frame; all sensors of a frame share its timestamp
    and ego pose. Timestamps are ``round(Frame.timestamp * 1e6)`` microseconds where these grow
    within a scene, else the previous one plus 0.5 s (2 Hz, the nuScenes key-frame rate). Box
    ``size`` is written w, l, h; quaternions w, x, y, z; visibility as the token of its bin.
    Lidar points are stored in a LIDAR_TOP frame at ``LIDAR_TRANSLATION`` above the ego origin
    (no rotation). Tokens are 32 hex digits derived from the content's position, so the same
    frames always export to the same tables.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vrkit.data.frame import Frame
from vrkit.errors import ConfigError, UnsupportedRigError
from vrkit.geometry.transforms import matrix_to_quaternion
from vrkit.interfaces import Exporter
from vrkit.rig import PinholeModel

from vrkit_nuscenes.tables import LIDAR, SPLITS_FILE, TABLE_NAMES, VISIBILITY_LEVELS, visibility_token

__all__ = ["NuScenesExporter", "export_nuscenes", "LIDAR_TRANSLATION"]

#: Where the exported LIDAR_TOP sensor sits in the ego frame (metres; nuScenes' roof is ~1.84 m).
LIDAR_TRANSLATION = (0.0, 0.0, 1.84)
KEYFRAME_STEP_US = 500_000
MAP_FILE = "maps/vrkit_blank.png"


def _token(*parts: Any) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("._") or "scene"


def _pose_fields(T: np.ndarray) -> dict[str, list[float]]:
    return {"translation": [float(v) for v in T[:3, 3]], "rotation": [float(v) for v in matrix_to_quaternion(T[:3, :3])]}


class _Writer:
    """Accumulates table rows while frames stream past; files are written as they come."""

    def __init__(self, folder: Path, image_format: str, jpeg_quality: int) -> None:
        self.folder, self.image_format, self.jpeg_quality = folder, image_format, int(jpeg_quality)
        self.rows: dict[str, list[dict]] = {name: [] for name in TABLE_NAMES}
        self.rows["visibility"] = [
            {"token": tok, "level": level, "description": f"visibility of whole object is between {round(lo * 100)} and {round(hi * 100)}%"}
            for tok, (level, lo, hi) in VISIBILITY_LEVELS.items()
        ]
        self._sensors: dict[str, str] = {}
        self._calibrations: dict[tuple, str] = {}
        self._categories: dict[str, str] = {}
        self._instances: dict[tuple, dict] = {}
        self._last_ann: dict[str, dict] = {}
        self._last_sd: dict[tuple[str, str], dict] = {}
        self.splits: dict[str, list[str]] = {}
        self._scene: dict | None = None
        self._scene_key: tuple | None = None
        self._last_sample: dict | None = None
        self._last_ts = -1
        self.frames = 0

    def sensor(self, channel: str, modality: str) -> str:
        if channel not in self._sensors:
            self._sensors[channel] = _token("sensor", channel)
            self.rows["sensor"].append({"token": self._sensors[channel], "channel": channel, "modality": modality})
        return self._sensors[channel]

    def calibration(self, channel: str, modality: str, sensor_to_ego: np.ndarray, K: np.ndarray | None) -> str:
        fields = _pose_fields(sensor_to_ego)
        intrinsic = [] if K is None else [[float(v) for v in row] for row in K]
        key = (channel, json.dumps(fields), json.dumps(intrinsic))
        if key not in self._calibrations:
            tok = _token("calibrated_sensor", *key)
            self._calibrations[key] = tok
            self.rows["calibrated_sensor"].append({"token": tok, "sensor_token": self.sensor(channel, modality), **fields, "camera_intrinsic": intrinsic})
        return self._calibrations[key]

    def category(self, name: str) -> str:
        if name not in self._categories:
            self._categories[name] = _token("category", name)
            self.rows["category"].append({"token": self._categories[name], "name": name, "description": ""})
        return self._categories[name]

    def begin_scene(self, split: str, scene: str, rig_name: str) -> None:
        name = f"{split}-{_safe_name(scene)}" if scene else split
        taken = {s["name"] for s in self.rows["scene"]}
        base, k = name, 1
        while name in taken:  # a scene name seen again later in the split: a new scene
            k += 1
            name = f"{base}-{k}"
        log = {"token": _token("log", name), "logfile": f"vrkit-{name}", "vehicle": rig_name, "date_captured": "", "location": "vrkit"}
        self.rows["log"].append(log)
        self._log = log
        self._scene = {"token": _token("scene", name), "name": name, "description": f"exported by vrkit from split {split}",
                       "log_token": log["token"], "nbr_samples": 0, "first_sample_token": "", "last_sample_token": ""}
        self.rows["scene"].append(self._scene)
        self.splits.setdefault(split, []).append(name)
        self._last_sample, self._last_ts = None, -1
        self._last_sd, self._last_ann = {}, {}

    def _sample_data(self, sample: dict, channel: str, modality: str, calib: str, pose: np.ndarray, ext: str,
                     fileformat: str, data: bytes, width: int, height: int) -> None:
        ts = sample["timestamp"]
        filename = f"samples/{channel}/{self._log['logfile']}__{channel}__{ts}.{ext}"
        path = self.folder / filename
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        tok = _token("sample_data", sample["token"], channel)
        self.rows["ego_pose"].append({"token": tok, **_pose_fields(pose), "timestamp": ts})
        row = {"token": tok, "sample_token": sample["token"], "ego_pose_token": tok, "calibrated_sensor_token": calib,
               "timestamp": ts, "fileformat": fileformat, "is_key_frame": True, "height": height, "width": width,
               "filename": filename, "prev": "", "next": ""}
        prev = self._last_sd.get((self._scene["token"], channel))
        if prev is not None:
            prev["next"], row["prev"] = tok, prev["token"]
        self._last_sd[(self._scene["token"], channel)] = row
        self.rows["sample_data"].append(row)

    def add(self, frame: Frame, index: int) -> None:
        import cv2

        scene = self._scene
        ts = int(round(frame.timestamp * 1e6))
        ts = ts if ts > self._last_ts and ts >= 0 else self._last_ts + KEYFRAME_STEP_US if self._last_ts >= 0 else 0
        self._last_ts = ts
        sample = {"token": _token("sample", scene["name"], index), "timestamp": ts, "prev": "", "next": "", "scene_token": scene["token"]}
        if self._last_sample is not None:
            self._last_sample["next"], sample["prev"] = sample["token"], self._last_sample["token"]
        else:
            scene["first_sample_token"] = sample["token"]
        scene["last_sample_token"] = sample["token"]
        scene["nbr_samples"] += 1
        self._last_sample = sample
        self.rows["sample"].append(sample)

        pose = np.asarray(frame.ego_pose, dtype=np.float64)
        for k, cam in enumerate(frame.rig.cameras):
            if not isinstance(cam.model, PinholeModel):
                raise UnsupportedRigError(
                    f"frame {frame.token or index}: camera {cam.name} is {cam.model.kind}; nuScenes stores pinhole "
                    "images only: rectify the rig first (vrkit.rig.rectify)"
                )
            rgb = (frame.images[k].detach().cpu().clamp(0, 1).permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
            if self.image_format == "png":
                ok, buf = cv2.imencode(".png", rgb[..., ::-1])
            else:
                ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise ConfigError(f"frame {frame.token or index}: cannot encode camera {cam.name} as {self.image_format}")
            calib = self.calibration(cam.name, "camera", np.asarray(cam.sensor_to_ego), cam.intrinsics)
            self._sample_data(sample, cam.name, "camera", calib, pose, self.image_format, self.image_format, buf.tobytes(), cam.width, cam.height)

        lidar = frame.lidar_points
        if lidar is not None:
            pts = lidar.detach().cpu().double().numpy().reshape(-1, 3)
            cloud = np.zeros((len(pts), 5), np.float32)
            cloud[:, :3] = pts - np.asarray(LIDAR_TRANSLATION)
            lidar_pose = np.eye(4)
            lidar_pose[:3, 3] = LIDAR_TRANSLATION
            calib = self.calibration(LIDAR, "lidar", lidar_pose, None)
            self._sample_data(sample, LIDAR, "lidar", calib, pose, "pcd.bin", "pcd", cloud.tobytes(), 0, 0)

        boxes = frame.boxes
        world = boxes.transform(pose) if len(boxes) else boxes
        inside = _points_in_boxes(boxes, None if lidar is None else lidar.detach().cpu().double().numpy())
        for m in range(len(world)):
            self._annotation(sample, world, m, int(inside[m]))
        self.frames += 1

    def _annotation(self, sample: dict, world, m: int, lidar_pts: int) -> None:
        category = world.category[m]
        key = (self._scene["token"], int(world.instance[m]), category)
        instance = self._instances.get(key)
        if instance is None:
            instance = {"token": _token("instance", *key), "category_token": self.category(category), "nbr_annotations": 0,
                        "first_annotation_token": "", "last_annotation_token": ""}
            self._instances[key] = instance
            self.rows["instance"].append(instance)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = world.rotation[m].numpy(), world.center[m].numpy()
        l, w, h = (float(v) for v in world.size[m])  # noqa: E741
        tok = _token("sample_annotation", sample["token"], *key)
        row = {"token": tok, "sample_token": sample["token"], "instance_token": instance["token"], "attribute_tokens": [],
               "visibility_token": visibility_token(float(world.visibility[m])), **_pose_fields(T), "size": [w, l, h],
               "num_lidar_pts": lidar_pts, "num_radar_pts": 0, "prev": "", "next": ""}
        prev = self._last_ann.get(instance["token"])
        if prev is not None:
            prev["next"], row["prev"] = tok, prev["token"]
        else:
            instance["first_annotation_token"] = tok
        instance["last_annotation_token"] = tok
        instance["nbr_annotations"] += 1
        self._last_ann[instance["token"]] = row
        self.rows["sample_annotation"].append(row)

    def finish(self, version: str) -> None:
        import cv2

        (self.folder / MAP_FILE).parent.mkdir(parents=True, exist_ok=True)
        (self.folder / MAP_FILE).write_bytes(cv2.imencode(".png", np.zeros((10, 10), np.uint8))[1].tobytes())
        # The devkit reads map[0] and looks every log up in some map's log_tokens.
        self.rows["map"] = [{"token": _token("map", "vrkit"), "log_tokens": [l["token"] for l in self.rows["log"]],  # noqa: E741
                             "category": "semantic_prior", "filename": MAP_FILE}]
        tables = self.folder / version
        tables.mkdir(parents=True, exist_ok=True)
        for name in TABLE_NAMES:
            (tables / f"{name}.json").write_text(json.dumps(self.rows[name], indent=0))
        (tables / SPLITS_FILE).write_text(json.dumps(self.splits, indent=1))


def _points_in_boxes(boxes, points: np.ndarray | None) -> np.ndarray:
    """How many ``points [P, 3]`` (ego frame) lie inside each box (``num_lidar_pts``)."""
    counts = np.zeros(len(boxes), dtype=np.int64)
    if points is None or len(points) == 0:
        return counts
    for m in range(len(boxes)):
        local = (points - boxes.center[m].numpy()) @ boxes.rotation[m].numpy()
        counts[m] = int(np.all(np.abs(local) <= boxes.size[m].numpy() / 2, axis=1).sum())
    return counts


def export_nuscenes(
    splits: Mapping[str, Sequence[Frame]],
    out: str | os.PathLike,
    *,
    version: str = "v1.0-vrkit",
    image_format: str = "jpg",
    jpeg_quality: int = 95,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Write ``{split: frames}`` to the folder ``out`` as a nuScenes data set; returns ``out``.

    Atomic: everything is written to a temporary sibling folder that is renamed to ``out`` at
    the end, so an interrupted export leaves nothing half-written (and an old ``out``, replaced
    only with ``overwrite=True``, intact until then).

    Example:
        >>> import tempfile, pathlib
        >>> from vrkit.testing import BoringDataset
        >>> data = BoringDataset(num_frames=2)
        >>> out = export_nuscenes({"train": data.frames("train")}, pathlib.Path(tempfile.mkdtemp()) / "nusc")
        >>> sorted(p.name for p in (out / "v1.0-vrkit").iterdir())[:3]
        ['attribute.json', 'calibrated_sensor.json', 'category.json']
    """
    out = Path(out)
    if image_format not in ("jpg", "png"):
        raise ConfigError(f"image_format must be 'jpg' or 'png', got {image_format!r}", key="image_format")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", version):
        raise ConfigError(f"version must be a folder name such as v1.0-vrkit, got {version!r}", key="version")
    if out.exists() and not overwrite:
        raise ConfigError(f"output folder exists: {out} (pass overwrite / --force to replace it)", key="out")
    if not splits:
        raise ConfigError("nothing to export: no splits given", key="split")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    bar = None
    try:
        writer = _Writer(tmp, image_format, jpeg_quality)
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=sum(len(f) for f in splits.values()), desc="export nuscenes", unit="frame")
        for split, frames in splits.items():
            current = None
            for k in range(len(frames)):
                frame = frames[k]
                if frame.scene != current or writer._scene is None:
                    writer.begin_scene(split, frame.scene, frame.rig.name)
                    current = frame.scene
                writer.add(frame, k)
                if bar is not None:
                    bar.update()
        if bar is not None:
            bar.close()
        if writer.frames == 0:
            raise ConfigError("nothing to export: the splits hold no frames", key="split")
        writer.finish(version)
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if bar is not None:  # closing twice is harmless; on failure it ends the bar's line before the error
            bar.close()
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


class NuScenesExporter(Exporter):
    """``nuscenes`` exporter plugin: :func:`export_nuscenes` with its options fixed at construction.

    Args:
        version: the version folder to write (``v1.0-vrkit``; ``v1.0-mini`` etc. for code that
            hard-codes the official names).
        image_format: ``"jpg"`` (as nuScenes) or ``"png"`` (lossless).
        jpeg_quality: 0..100.
    """

    def __init__(self, version: str = "v1.0-vrkit", image_format: str = "jpg", jpeg_quality: int = 95) -> None:
        self.version, self.image_format, self.jpeg_quality = str(version), str(image_format), int(jpeg_quality)

    def export(self, splits: Mapping[str, Sequence[Frame]], out: str | os.PathLike, *, overwrite: bool = False, progress: bool = False) -> Path:
        return export_nuscenes(splits, out, version=self.version, image_format=self.image_format,
                               jpeg_quality=self.jpeg_quality, overwrite=overwrite, progress=progress)
