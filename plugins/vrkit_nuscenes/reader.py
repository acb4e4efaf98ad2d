"""``nuscenes``: a data set in the nuScenes v1.0 format, read from its JSON tables directly.

No dependency on nuscenes-devkit (which pins numpy below 2). Opening a data set reads each table
once and builds token indexes; a frame's images and lidar file are read when the frame is.

Convention:
    Frames are the key frames (``sample`` rows) of the split's scenes, in time order.
    ``Frame.ego_pose`` is ``world_T_ego`` of the *reference* sensor chosen by ``ego_frame``
    (LIDAR_TOP's ego pose, as LSS and CVT, or the first camera's); boxes, ``lidar_points`` and
    BEV labels are in that ego frame. Camera extrinsics are ``calibrated_sensor`` (camera to the
    camera's own ego pose) unless ``motion_compensation`` folds the ego motion between the
    reference and the camera timestamps into them, as CVT does. Lidar depth always follows the
    full chain lidar -> ego(t_lidar) -> global -> ego(t_cam) -> camera.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import struct
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from vrkit.data.bev import BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.data.labels import LabelDefinition
from vrkit.data.sequence import LazyFrames
from vrkit.errors import ConfigError, DataError, UnsupportedRigError, VrkitError
from vrkit.geometry.transforms import invert_transform, make_transform, matrix_to_quaternion, quaternion_to_matrix, transform_points
from vrkit.interfaces import DatasetAdapter
from vrkit.rig import CameraSpec, PinholeModel, RigSpec

from vrkit_nuscenes.bev import DEFAULT_DEFINITION, bev_grid, bev_labels, vehicle_definition
from vrkit_nuscenes.tables import LIDAR, SPLITS_FILE, Tables, load_tables, safe_path, visibility_fraction

__all__ = ["NuScenesAdapter", "MINI_SPLITS", "SPLITS_FILE", "image_size", "pose_matrix", "read_points"]

#: The official split of v1.0-mini (8 training and 2 validation scenes).
MINI_SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094", "scene-1100"),
    "val": ("scene-0103", "scene-0916"),
}

_EGO_FRAMES = ("lidar", "camera")


def pose_matrix(row: Mapping, what: str) -> np.ndarray:
    """``[4, 4]`` from a row's ``translation`` [3] and ``rotation`` [4] (w, x, y, z); DataError if malformed."""
    try:
        t = np.asarray(row["translation"], dtype=np.float64).reshape(3)
        q = np.asarray(row["rotation"], dtype=np.float64).reshape(4)
    except (KeyError, TypeError, ValueError):
        raise DataError(f"{what}: expected translation [3] and rotation [4] (w, x, y, z)") from None
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise DataError(f"{what}: expected a finite translation and a unit quaternion, got rotation {q.tolist()}")
    return make_transform(quaternion_to_matrix(q), t)


#: Bytes of one lidar point in a ``.pcd.bin``: five float32 (x, y, z, intensity, ring).
POINT_BYTES = 5 * 4


def _lidar_size_problem(size: int, path: Path) -> str | None:
    if size % POINT_BYTES:
        return f"lidar file {path} holds {size} bytes, expected a multiple of {POINT_BYTES} (points of five float32: x, y, z, intensity, ring)"
    return None


def read_points(path: Path, what: str) -> np.ndarray:
    """LIDAR_TOP points ``[P, 3]`` (sensor frame) from a ``.pcd.bin`` of float32 (x, y, z, intensity, ring)."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{what}: lidar file missing: {path}") from None
    except OSError as err:
        raise DataError(f"{what}: cannot read lidar file {path}: {err}") from None
    # Checked on bytes: reading float32 would silently drop the tail of a file cut mid-number.
    problem = _lidar_size_problem(len(raw), path)
    if problem:
        raise DataError(f"{what}: {problem}")
    return np.frombuffer(raw, dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)


_PNG = b"\x89PNG\r\n\x1a\n"
#: JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic): they hold the size.
_JPEG_SOF = frozenset((0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))


def image_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` of a PNG or JPEG from its header, without decoding the pixels.

    None when the header does not say (another format, or a file cut short inside the header):
    the caller then decodes the image to find out.
    """
    with open(path, "rb") as f:
        head = f.read(24)
        if head[:8] == _PNG and head[12:16] == b"IHDR" and len(head) == 24:
            width, height = struct.unpack(">II", head[16:24])
            return int(width), int(height)
        if head[:2] != b"\xff\xd8":
            return None
        f.seek(2)
        while True:
            if f.read(1) != b"\xff":
                return None
            marker = f.read(1)
            while marker == b"\xff":  # fill bytes before a marker
                marker = f.read(1)
            if not marker or marker[0] in (0xD9, 0xDA):  # the end, or pixels before any frame header
                return None
            if marker[0] == 0x01 or 0xD0 <= marker[0] <= 0xD7:  # markers without a segment
                continue
            length = f.read(2)
            if len(length) < 2:
                return None
            if marker[0] in _JPEG_SOF:
                segment = f.read(5)  # precision, height, width
                if len(segment) < 5:
                    return None
                height, width = struct.unpack(">HH", segment[1:5])
                return int(width), int(height)
            f.seek(int.from_bytes(length, "big") - 2, 1)


@dataclass
class _Record:
    """What indexing learnt about one key frame; the frame itself is read on demand."""

    sample: dict
    scene: str
    cameras: tuple[dict, ...]  # key-frame sample_data rows, one per requested camera
    lidar: dict | None
    neighbours: dict[int, int] = field(default_factory=dict)
    #: For a camera sweep (not a key frame): ``(previous sample, weight of the next one)`` to
    #: interpolate boxes between the two key frames around it.
    interpolate: tuple[dict, float] | None = None

    @property
    def token(self) -> str:
        return self.sample["token"] if self.interpolate is None else self.cameras[0]["token"]

    @property
    def timestamp(self) -> int:
        return self.sample["timestamp"] if self.interpolate is None else self.cameras[0]["timestamp"]


class NuScenesAdapter(DatasetAdapter):
    """Frames of a nuScenes-format data set (nuScenes itself, or any export to its format).

    Args:
        root: the data root (holds ``samples/``, ``maps/`` and the version folder).
        version: the version folder, e.g. ``"v1.0-mini"``, ``"v1.0-trainval"`` or your own.
        cameras: camera channels, in the order of ``Frame.images``.
        splits: ``{split: [scene names]}``, the path of a JSON/YAML file holding one, or
            ``"official"`` (the official train/val/test scene lists, read from nuscenes-devkit,
            which must then be installed). Default: the version folder's ``splits.json`` if
            present, else the official split of v1.0-mini, else one split ``"all"`` with every
            scene; never whatever happens to be importable, so a data set has the same splits on
            every machine.
        bev: the vehicle definition the data set's BEV labels use, ``"lss"`` or ``"cvt"``
            (:attr:`grid_classes`, :attr:`min_visibility`; see :mod:`vrkit_nuscenes.bev`): the
            labels ``vrkit run`` trains and scores on (:meth:`label_definition`).
        ego_frame: which ego pose defines the frame of boxes and BEV labels: ``"lidar"`` (the
            LIDAR_TOP key frame's, as LSS and CVT) or ``"camera"`` (the first camera's).
        motion_compensation: fold the ego motion between the reference and each camera's
            timestamp into the camera's extrinsics (CVT); off, extrinsics are the
            ``calibrated_sensor`` rows (LSS), so a recording's rig is one constant rig.
        lidar: read LIDAR_TOP points (``lidar_points``) and project them into each camera
            (``lidar_depth``, sparse, metres along the optical axis, 0 where no return).
        image_size: ``(width, height)`` to resize images to on reading (intrinsics follow).
        crop: ``(left, top, width, height)``: the window of the (resized) images to keep; the
            principal point follows. The official LSS loader's test-time view is
            ``image_size: [352, 198], crop: [0, 48, 352, 128]``; CVT's is
            ``image_size: [480, 270], crop: [0, 46, 480, 224]``.
        skip_bad_frames: leave out key frames with a dangling token, a malformed annotation,
            ego pose (non-finite, or a rotation that is not a unit quaternion) or camera
            calibration, a missing image or lidar file, an image whose header gives another size
            than its ``sample_data`` row, or a lidar file whose size is not a whole number of
            points, and print how many were skipped, instead of failing. These are checked when
            the split is indexed, from the tables and file headers; a file damaged past its
            header (a JPEG cut short inside its pixels) still fails when the frame is read.
            Without it, each of these fails at the latest when the frame is read, in one line
            naming the frame token and the file.
        sweeps: also serve the camera sweeps between key frames (nuScenes records cameras at
            12 Hz, key frames at 2 Hz), so ``neighbours`` are the frames just before and after
            in time. Needs ``ego_frame="camera"``. A sweep's other cameras are their sweeps
            nearest in time; its boxes are interpolated between the key frames around it
            (linear centres, slerped rotations, matched by instance; objects not in the previous
            key frame keep the next one's box), as nuscenes-devkit's ``get_boxes`` does; sweeps
            have no lidar.

    Raises:
        DataError: a missing or malformed table, a dangling token, an unsafe or missing file
            (one line naming the table, token or file).
    """

    renders_any_rig = False

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        from vrkit_nuscenes.example import example_root

        return {"root": str(example_root()), "version": "v1.0-vrkit"}

    def __init__(
        self,
        root: str | Path,
        version: str = "v1.0-mini",
        cameras: Sequence[str] | str = ("CAM_FRONT",),
        splits: Mapping[str, Sequence[str]] | str | Path | None = None,
        bev: str = DEFAULT_DEFINITION,
        ego_frame: str = "lidar",
        motion_compensation: bool = False,
        lidar: bool = True,
        image_size: Sequence[int] | None = None,
        crop: Sequence[int] | None = None,
        skip_bad_frames: bool = False,
        sweeps: bool = False,
    ) -> None:
        if root is None or not str(root):
            raise ConfigError("expected the path of a nuScenes-format data set (the folder holding the version folder)", key="root")
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise ConfigError(f"nuScenes data root not found: {self.root}", key="root")
        self.version = str(version)
        if not (self.root / self.version).is_dir():
            found = sorted(p.name for p in self.root.iterdir() if p.is_dir() and (p / "scene.json").is_file())
            raise ConfigError(f"{self.root} has no version folder {self.version!r} (the folder of the JSON tables); "
                              f"version folders there: {', '.join(found) if found else '(none)'}", key="version")
        self.cameras = (cameras,) if isinstance(cameras, str) else tuple(str(c) for c in cameras)
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"expected one or more distinct camera channels, got {list(self.cameras)}", key="cameras")
        self.definition = vehicle_definition(bev)
        if ego_frame not in _EGO_FRAMES:
            raise ConfigError(f"ego_frame must be one of {', '.join(_EGO_FRAMES)}, got {ego_frame!r}", key="ego_frame")
        self.ego_frame = ego_frame
        self.motion_compensation = bool(motion_compensation)
        self.lidar = bool(lidar)
        self.image_size = None if image_size is None else tuple(int(v) for v in image_size)
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) <= 0):
            raise ConfigError(f"expected image_size [width, height] > 0, got {list(image_size)}", key="image_size")
        self.crop = None if crop is None else tuple(int(v) for v in crop)
        if self.crop is not None and (len(self.crop) != 4 or min(self.crop[:2]) < 0 or min(self.crop[2:]) <= 0):
            raise ConfigError(f"expected crop [left, top, width, height] in pixels, got {list(crop)}", key="crop")
        self.skip_bad_frames = bool(skip_bad_frames)
        self.sweeps = bool(sweeps)
        if self.sweeps and self.ego_frame != "camera":
            raise ConfigError("sweeps=True needs ego_frame='camera' (camera sweeps have no LIDAR_TOP key frame)", key="sweeps")
        #: ``(token, reason)`` of every key frame left out because of bad data (``skip_bad_frames``).
        self.skipped: list[tuple[str, str]] = []

        self.tables: Tables = load_tables(self.root / self.version)
        self._index()
        self._split_scenes = self._resolve_splits(splits)
        self._records: dict[str, list[_Record]] = {}
        self._rigs: dict[tuple, RigSpec] = {}
        self._source: RigSpec | None = None

    # -- the BEV definition -----------------------------------------------------------------------

    @classmethod
    def label_definition(cls, options: Mapping[str, Any]) -> LabelDefinition:
        """The vehicle definition ``options["bev"]`` names, as the runner labels with it."""
        return vehicle_definition(options.get("bev", DEFAULT_DEFINITION)).labels

    @property
    def grid_classes(self) -> dict[str, tuple[str, ...]]:
        """``BEVGrid.classes`` of the chosen vehicle definition."""
        return dict(self.definition.classes)

    @property
    def min_visibility(self) -> float:
        """``BEVGrid.rasterize(min_visibility=)`` of the chosen vehicle definition."""
        return self.definition.min_visibility

    def bev_labels(self, frame: Frame, grid: BEVGrid | None = None) -> torch.Tensor:
        """``[C, X, Y]`` labels of ``frame`` with the chosen vehicle definition.

        ``grid`` defaults to the LSS/CVT grid (100 m x 100 m, 0.5 m cells) with the definition's
        classes; a given grid keeps its own extent and classes, and the definition decides which
        vehicles count (as in ``vrkit run``).
        """
        return bev_labels(frame.boxes, grid or bev_grid(self.definition), self.definition)

    # -- indexing ---------------------------------------------------------------------------------

    def _index(self) -> None:
        t = self.tables
        cameras = sorted(s["channel"] for s in t.rows["sensor"] if s["modality"] == "camera")
        for channel in self.cameras:
            if channel not in cameras:
                raise ConfigError(f"{t.file('sensor')} has no camera channel {channel!r}; camera channels: {', '.join(cameras) or '(none)'}", key="cameras")
        self._channel: dict[str, str] = {}  # calibrated_sensor token -> channel
        for cs in t.rows["calibrated_sensor"]:
            sensor = t.get("sensor", cs["sensor_token"], f"calibrated_sensor {cs['token']}")
            self._channel[cs["token"]] = sensor["channel"]
        wanted = set(self.cameras) | {LIDAR}
        self._keyframes: dict[tuple[str, str], dict] = {}  # (sample token, channel) -> sample_data
        self._by_scene: dict[tuple[str, str], list[dict]] = {}  # (scene token, channel) -> sample_data (sweeps)
        for sd in t.rows["sample_data"]:
            if not sd["is_key_frame"] and not self.sweeps:
                continue
            channel = self._channel.get(sd["calibrated_sensor_token"])
            if channel is None:
                t.get("calibrated_sensor", sd["calibrated_sensor_token"], f"sample_data {sd['token']}")
            if channel not in wanted:
                continue
            if sd["is_key_frame"]:
                self._keyframes[(sd["sample_token"], channel)] = sd
            if self.sweeps and channel in self.cameras:
                scene = t.get("sample", sd["sample_token"], f"sample_data {sd['token']}")["scene_token"]
                self._by_scene.setdefault((scene, channel), []).append(sd)
        for rows in self._by_scene.values():
            rows.sort(key=lambda r: r["timestamp"])
        self._annotations: dict[str, list[dict]] = {}
        for ann in t.rows["sample_annotation"]:
            self._annotations.setdefault(ann["sample_token"], []).append(ann)
        self._instance_id = {row["token"]: k for k, row in enumerate(t.rows["instance"])}
        self._scenes_by_name = {s["name"]: s for s in t.rows["scene"]}

    def _scene_samples(self, scene: dict) -> list[dict]:
        """The scene's samples from ``first_sample_token`` along ``next``, checking the links."""
        t, out, seen = self.tables, [], set()
        token, referrer = scene["first_sample_token"], f"scene {scene['token']} ({scene['name']})"
        while token:
            if token in seen:
                raise DataError(f"{t.file('sample')}: the next links of scene {scene['name']} loop back to sample {token!r}")
            seen.add(token)
            sample = t.get("sample", token, referrer)
            if sample["scene_token"] != scene["token"]:
                raise DataError(f"{t.file('sample')}: sample {token!r} follows scene {scene['name']} but has scene_token {sample['scene_token']!r}")
            out.append(sample)
            token, referrer = sample["next"], f"the next link of sample {token}"
        return out

    def _resolve_splits(self, splits) -> dict[str, tuple[str, ...]]:
        names = list(self._scenes_by_name)
        where, lenient = "splits", False  # official lists name scenes a partial copy may lack
        if isinstance(splits, str) and splits == "official":
            official = _devkit_splits(self.version)
            if official is None:
                raise ConfigError(f"splits: 'official' reads nuscenes-devkit's scene lists for {self.version!r}; install "
                                  "nuscenes-devkit (and use a v1.0-trainval, -test or -mini version), or give "
                                  "{split: [scene names]} or a splits.json", key="splits")
            splits, lenient = official, True
        elif isinstance(splits, (str, Path)):
            where = str(splits)
            splits = _read_mapping(Path(splits).expanduser())
        elif splits is None:
            path = self.root / self.version / SPLITS_FILE
            if path.is_file():
                where, splits = str(path), _read_mapping(path)
            elif self.version == "v1.0-mini" and set(names) & set(MINI_SPLITS["train"]):
                splits, lenient = MINI_SPLITS, True
            else:
                splits, lenient = {"all": names}, False
        if not isinstance(splits, Mapping) or not splits:
            raise ConfigError(f"expected a mapping of split names to lists of scene names, got {type(splits).__name__}", file=where if where != "splits" else None, key="splits")
        out = {}
        for split, scenes in splits.items():
            if isinstance(scenes, str) or not isinstance(scenes, Sequence):
                raise ConfigError(f"expected a list of scene names, got {scenes!r:.60}", file=where if where != "splits" else None, key=f"splits.{split}")
            present = [s for s in scenes if s in self._scenes_by_name]
            if len(present) < len(scenes) and not lenient:
                missing = next(s for s in scenes if s not in self._scenes_by_name)
                raise DataError(f"{self.tables.file('scene')}: split {split!r} names scene {missing!r}, which is not in the table")
            if present:
                out[str(split)] = tuple(present)
        if not out:
            raise DataError(f"{self.tables.file('scene')}: none of the split scenes are in the table")
        return out

    def _records_of(self, split: str) -> list[_Record]:
        self.check_split(split)
        if split not in self._records:
            records, bad = [], []
            for name in self._split_scenes[split]:
                scene = self._scenes_by_name[name]
                first = len(records)
                for sample in self._scene_samples(scene):
                    try:
                        records.append(self._record(sample, name))
                    except DataError as err:
                        if not self.skip_bad_frames:
                            raise
                        bad.append((sample["token"], str(err)))
                if self.sweeps:
                    records[first:] = self._with_sweeps(scene, records[first:])
                for k in range(first, len(records)):
                    records[k].neighbours = {o: k + o for o in (-1, 1) if first <= k + o < len(records)}
            if bad:
                self.skipped += bad
                print(f"nuscenes: skipped {len(bad)} of {len(records) + len(bad)} frame(s) of split {split!r} with bad data; "
                      f"first: frame {bad[0][0]}: {bad[0][1]}", file=sys.stderr)
            self._records[split] = records
        return self._records[split]

    def _record(self, sample: dict, scene: str) -> _Record:
        t, token = self.tables, sample["token"]
        cams = []
        for channel in self.cameras:
            sd = self._keyframes.get((token, channel))
            if sd is None:
                raise DataError(f"{t.file('sample_data')}: sample {token!r} has no key-frame sample_data of channel {channel}")
            cams.append(sd)
        lidar = self._keyframes.get((token, LIDAR))
        if lidar is None and self.ego_frame == "lidar":
            raise DataError(f"{t.file('sample_data')}: sample {token!r} has no {LIDAR} key frame to define the ego frame; "
                            "use ego_frame='camera' for a camera-only data set")
        for sd in cams + ([lidar] if lidar is not None else []):
            what = f"sample_data {sd['token']}"
            pose = t.get("ego_pose", sd["ego_pose_token"], what)
            cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"], what)
            path = safe_path(self.root, sd["filename"], what=f"{t.file('sample_data')}: {what}")
            if self.skip_bad_frames:
                pose_matrix(pose, f"{t.file('ego_pose')}: {sd['ego_pose_token']}")
                if sd is lidar:
                    pose_matrix(cs, f"{t.file('calibrated_sensor')}: {cs['token']}")
                    if self.lidar:
                        self._check_lidar_file(sd, path)
                else:
                    self._camera(sd)  # intrinsics, extrinsics, width and height
                    self._check_image_file(sd, path)
        for ann in self._annotations.get(token, ()):
            what = f"sample_annotation {ann['token']}"
            instance = t.get("instance", ann["instance_token"], what)
            t.get("category", instance["category_token"], f"instance {instance['token']}")
            if ann["visibility_token"]:
                t.get("visibility", ann["visibility_token"], what)
            if self.skip_bad_frames:
                self._box_row(ann)  # malformed numbers fail here rather than at read time
        return _Record(sample, scene, tuple(cams), lidar)

    @staticmethod
    def _check_lidar_file(sd: dict, path: Path) -> None:
        try:
            size = path.stat().st_size
        except OSError:
            raise DataError(f"sample_data {sd['token']}: lidar file missing: {path}") from None
        problem = _lidar_size_problem(size, path)
        if problem:
            raise DataError(f"sample_data {sd['token']}: {problem}")

    @staticmethod
    def _check_image_file(sd: dict, path: Path) -> None:
        """The image exists and is as large as its row says; from the header alone where it tells."""
        try:
            size = image_size(path)
        except OSError:
            raise DataError(f"sample_data {sd['token']}: image file missing: {path}") from None
        if size is None:
            import cv2

            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise DataError(f"sample_data {sd['token']}: image file unreadable: {path}")
            size = (bgr.shape[1], bgr.shape[0])
        if size != (sd["width"], sd["height"]):
            raise DataError(f"sample_data {sd['token']}: image {path} is {size[0]}x{size[1]}, the table says {sd['width']}x{sd['height']}")

    def _with_sweeps(self, scene: dict, keyframes: list[_Record]) -> list[_Record]:
        """The scene's key frames with the first camera's sweeps between them, in time order."""
        t = self.tables
        out = list(keyframes)
        for sd in self._by_scene.get((scene["token"], self.cameras[0]), []):
            if sd["is_key_frame"]:
                continue
            nxt = t.get("sample", sd["sample_token"], f"sample_data {sd['token']}")
            if not nxt["prev"]:
                continue  # before the first key frame: nothing to interpolate from
            prev = t.get("sample", nxt["prev"], f"the prev link of sample {nxt['token']}")
            span = nxt["timestamp"] - prev["timestamp"]
            alpha = min(max((sd["timestamp"] - prev["timestamp"]) / span, 0.0), 1.0) if span > 0 else 1.0
            cams = [sd] + [self._nearest(scene, channel, sd["timestamp"]) for channel in self.cameras[1:]]
            for c in cams:
                t.get("ego_pose", c["ego_pose_token"], f"sample_data {c['token']}")
                safe_path(self.root, c["filename"], what=f"{t.file('sample_data')}: sample_data {c['token']}")
            out.append(_Record(nxt, scene["name"], tuple(cams), None, interpolate=(prev, alpha)))
        out.sort(key=lambda r: r.timestamp)
        return out

    def _nearest(self, scene: dict, channel: str, timestamp: int) -> dict:
        rows = self._by_scene.get((scene["token"], channel))
        if not rows:
            raise DataError(f"{self.tables.file('sample_data')}: scene {scene['name']} has no sample_data of channel {channel}")
        return min(rows, key=lambda r: abs(r["timestamp"] - timestamp))

    # -- DatasetAdapter ---------------------------------------------------------------------------

    def splits(self) -> tuple[str, ...]:
        return tuple(self._split_scenes)

    def source_rig(self) -> RigSpec:
        """The rig of the first key frame of the first split, resized to ``image_size`` if given.

        A recording is calibrated per log, so frames of other logs may carry other rigs.
        """
        native = self._native_rig()
        rig = native.resized(*self.image_size) if self.image_size else native
        return self._cropped(rig, self.crop)

    @staticmethod
    def _cropped(rig: RigSpec, crop: tuple[int, int, int, int] | None) -> RigSpec:
        if crop is None:
            return rig
        try:
            return rig.cropped(*crop)
        except ConfigError as err:
            raise ConfigError(err.message, key="crop") from None

    def _native_rig(self) -> RigSpec:
        if self._source is None:
            for split in self.splits():
                records = self._records_of(split)
                if records:
                    with _naming(records[0]):
                        self._source = self._rig(records[0], *self._poses(records[0]))
                    break
            else:
                raise DataError(f"{self.tables.file('sample')}: no key frames in any split")
        return self._source

    def frames(self, split: str, rig: RigSpec | None = None) -> Sequence[Frame]:
        records = self._records_of(split)
        if rig is None or rig == self.source_rig():
            return _Frames(self, records, self.image_size, self.crop)
        w, h = rig.cameras[0].width, rig.cameras[0].height
        if rig != self._native_rig().resized(w, h):
            raise UnsupportedRigError(
                f"the nuScenes data set at {self.root} serves only its recorded rig {self.source_rig().name!r} "
                f"(optionally resized); it cannot produce rig {rig.name!r}"
            )
        return _Frames(self, records, (w, h), None)

    # -- reading one frame ------------------------------------------------------------------------

    def _poses(self, rec: _Record) -> tuple[np.ndarray, list[np.ndarray]]:
        """``world_T_ref`` and, per camera, ``world_T_ego`` at the camera's timestamp."""
        t = self.tables
        cam_poses = [pose_matrix(t.get("ego_pose", sd["ego_pose_token"]), f"{t.file('ego_pose')}: {sd['ego_pose_token']}") for sd in rec.cameras]
        if self.ego_frame == "lidar":
            tok = rec.lidar["ego_pose_token"]
            return pose_matrix(t.get("ego_pose", tok), f"{t.file('ego_pose')}: {tok}"), cam_poses
        return cam_poses[0], cam_poses

    def _camera(self, sd: dict, sensor_to_ego: np.ndarray | None = None) -> CameraSpec:
        t = self.tables
        cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"], f"sample_data {sd['token']}")
        what = f"{t.file('calibrated_sensor')}: {cs['token']}"
        try:
            K = np.asarray(cs["camera_intrinsic"], dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise DataError(f"{what}: camera_intrinsic must be a 3x3 matrix, got {cs['camera_intrinsic']!r:.60}") from None
        if abs(K[0, 1]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9:
            raise DataError(f"{what}: camera_intrinsic must be a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]], got {K.tolist()}")
        width, height = sd.get("width"), sd.get("height")
        if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
            raise DataError(f"{t.file('sample_data')}: {sd['token']}: a camera sample_data needs positive integer width and height, got {width!r}, {height!r}")
        pose = pose_matrix(cs, what) if sensor_to_ego is None else sensor_to_ego
        try:
            return CameraSpec(self._channel[cs["token"]], width, height, PinholeModel(K[0, 0], K[1, 1], K[0, 2], K[1, 2]), pose)
        except VrkitError as err:
            raise DataError(f"{what}: {err}") from None

    def _rig(self, rec: _Record, world_T_ref: np.ndarray, cam_poses: list[np.ndarray] | None = None) -> RigSpec:
        scene = self._scenes_by_name[rec.scene]
        log = self.tables.get("log", scene["log_token"], f"scene {scene['token']}")
        name = str(log.get("vehicle") or "nuscenes")
        if not self.motion_compensation:
            key = (name,) + tuple(sd["calibrated_sensor_token"] for sd in rec.cameras) + tuple(sd["width"] for sd in rec.cameras)
            if key not in self._rigs:
                self._rigs[key] = RigSpec(name, tuple(self._camera(sd) for sd in rec.cameras))
            return self._rigs[key]
        cams = []
        for sd, world_T_ego in zip(rec.cameras, cam_poses):
            cs = self.tables.get("calibrated_sensor", sd["calibrated_sensor_token"])
            ego_T_cam = pose_matrix(cs, f"{self.tables.file('calibrated_sensor')}: {cs['token']}")
            cams.append(self._camera(sd, invert_transform(world_T_ref) @ world_T_ego @ ego_T_cam))
        return RigSpec(name, tuple(cams))

    def _box_row(self, ann: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        what = f"{self.tables.file('sample_annotation')}: {ann['token']}"
        pose = pose_matrix(ann, what)
        try:
            w, l, h = (float(v) for v in ann["size"])
        except (TypeError, ValueError):
            raise DataError(f"{what}: size must be [width, length, height], got {ann['size']!r:.60}") from None
        if not all(math.isfinite(v) and v > 0 for v in (w, l, h)):
            raise DataError(f"{what}: size must be three positive numbers (w, l, h), got {[w, l, h]}")
        return pose[:3, 3], np.array([l, w, h]), pose[:3, :3]

    def boxes(self, rec: _Record, world_T_ref: np.ndarray) -> Boxes3D:
        """The key frame's annotations (interpolated for a sweep) in the reference ego frame."""
        anns = self._annotations.get(rec.sample["token"], [])
        if not anns:
            return Boxes3D.empty()
        t = self.tables
        rows = [self._box_row(a) for a in anns]
        if rec.interpolate is not None:
            prev, alpha = rec.interpolate
            before = {a["instance_token"]: a for a in self._annotations.get(prev["token"], [])}
            for k, a in enumerate(anns):
                if a["instance_token"] in before:
                    c0, _, R0 = self._box_row(before[a["instance_token"]])
                    c1, size, R1 = rows[k]
                    rows[k] = ((1 - alpha) * c0 + alpha * c1, size, _slerp(R0, R1, alpha))
        categories = []
        for a in anns:
            instance = t.get("instance", a["instance_token"], f"sample_annotation {a['token']}")
            categories.append(t.get("category", instance["category_token"], f"instance {instance['token']}")["name"])
        world = Boxes3D(
            center=torch.as_tensor(np.stack([r[0] for r in rows])),
            size=torch.as_tensor(np.stack([r[1] for r in rows])),
            rotation=torch.as_tensor(np.stack([r[2] for r in rows])),
            category=tuple(categories),
            instance=torch.as_tensor([self._instance_id[a["instance_token"]] for a in anns], dtype=torch.long),
            visibility=torch.as_tensor([visibility_fraction(a["visibility_token"]) for a in anns], dtype=torch.float64),
        )
        return world.transform(invert_transform(world_T_ref))

    def read(self, rec: _Record, size: tuple[int, int] | None, crop: tuple[int, int, int, int] | None = None) -> Frame:
        """One key frame, its images resized to ``size`` and then cropped to ``crop`` (left, top, width, height).

        Raises:
            DataError: one line naming the frame token and the bad file, row or table.
        """
        with _naming(rec):
            return self._read(rec, size, crop)

    def _read(self, rec: _Record, size: tuple[int, int] | None, crop: tuple[int, int, int, int] | None) -> Frame:
        import cv2

        t = self.tables
        world_T_ref, cam_poses = self._poses(rec)
        rig = self._rig(rec, world_T_ref, cam_poses)
        if size is not None:
            rig = rig.resized(*size)
        full = rig
        rig = self._cropped(rig, crop)
        images = []
        for sd, cam in zip(rec.cameras, full.cameras):
            path = safe_path(self.root, sd["filename"], what=f"{t.file('sample_data')}: sample_data {sd['token']}")
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                state = "missing" if not path.is_file() else "unreadable"
                raise DataError(f"sample_data {sd['token']}: image file {state}: {path}")
            if bgr.shape[:2] != (sd["height"], sd["width"]):
                raise DataError(f"sample_data {sd['token']}: image {path} is {bgr.shape[1]}x{bgr.shape[0]}, the table says {sd['width']}x{sd['height']}")
            if (cam.width, cam.height) != (sd["width"], sd["height"]):
                bgr = cv2.resize(bgr, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
            if crop is not None:
                left, top, w, h = crop
                bgr = bgr[top : top + h, left : left + w]
            images.append(torch.from_numpy(np.ascontiguousarray(bgr[..., ::-1].transpose(2, 0, 1))))
        lidar_points = lidar_depth = None
        if self.lidar and rec.lidar is not None:
            lidar_points, lidar_depth = self._lidar(rec, rig, world_T_ref, cam_poses)
        sample = rec.sample
        return Frame(
            images=torch.stack(images).float() / 255.0,
            rig=rig,
            boxes=self.boxes(rec, world_T_ref),
            ego_pose=world_T_ref,
            scene=rec.scene,
            timestamp=rec.timestamp / 1e6,
            token=rec.token,
            lidar_depth=lidar_depth,
            lidar_points=lidar_points,
            neighbours=dict(rec.neighbours),
        )

    def _lidar(self, rec: _Record, rig: RigSpec, world_T_ref: np.ndarray, cam_poses: list[np.ndarray]):
        from vrkit.render.lidar import sparse_depth

        t, sd = self.tables, rec.lidar
        what = f"sample_data {sd['token']}"
        points = read_points(safe_path(self.root, sd["filename"], what=f"{t.file('sample_data')}: {what}"), what)
        cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"], what)
        world_T_lidar_ego = pose_matrix(t.get("ego_pose", sd["ego_pose_token"], what), f"{t.file('ego_pose')}: {sd['ego_pose_token']}")
        world_T_lidar = world_T_lidar_ego @ pose_matrix(cs, f"{t.file('calibrated_sensor')}: {cs['token']}")
        ref_T_world = invert_transform(world_T_ref)
        points_ref = transform_points(ref_T_world @ world_T_lidar, points)
        depth = []
        for sd_cam, cam, world_T_cam_ego in zip(rec.cameras, rig.cameras, cam_poses):
            # The camera's true pose in the reference frame: ego motion between the two timestamps included.
            cs_cam = t.get("calibrated_sensor", sd_cam["calibrated_sensor_token"])
            ego_T_cam = pose_matrix(cs_cam, f"{t.file('calibrated_sensor')}: {cs_cam['token']}")
            true_cam = cam.with_pose(ref_T_world @ world_T_cam_ego @ ego_T_cam)
            depth.append(torch.from_numpy(sparse_depth(points_ref, true_cam)))
        return torch.as_tensor(points_ref, dtype=torch.float32), torch.stack(depth)[:, None]


class _Frames(LazyFrames):
    """The lazy frames of one split: indexing reads one key frame's files."""

    def __init__(self, data: NuScenesAdapter, records: list[_Record], size: tuple[int, int] | None,
                 crop: tuple[int, int, int, int] | None = None) -> None:
        super().__init__(len(records), functools.partial(_read_record, data, records, size, crop))
        self._records = records

    def tokens(self) -> list[str]:
        """Tokens of the frames (samples; sample_data for sweeps), in order (no files are read)."""
        return [r.token for r in self._records]


def _read_record(data: NuScenesAdapter, records: list[_Record], size: tuple[int, int] | None,
                 crop: tuple[int, int, int, int] | None, index: int) -> Frame:
    return data.read(records[index], size, crop)


@contextlib.contextmanager
def _naming(rec: _Record):
    """Prefix a DataError with the frame it concerns: a row or file alone does not say which frame broke."""
    try:
        yield
    except DataError as err:
        raise DataError(f"frame {rec.token}: {err}") from None


def _slerp(R0: np.ndarray, R1: np.ndarray, alpha: float) -> np.ndarray:
    """The rotation ``alpha`` of the way from ``R0`` to ``R1`` along the shorter arc."""
    q0, q1 = matrix_to_quaternion(R0), matrix_to_quaternion(R1)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 1 - 1e-12:
        q = q0 + alpha * (q1 - q0)
    else:
        theta = math.acos(dot)
        q = (math.sin((1 - alpha) * theta) * q0 + math.sin(alpha * theta) * q1) / math.sin(theta)
    return quaternion_to_matrix(q / np.linalg.norm(q))


def _read_mapping(path: Path) -> Any:
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"cannot read the splits file: {err.strerror or err}", file=str(path)) from None
    from vrkit._yaml import DuplicateKeyError, load_json, load_yaml

    try:
        if path.suffix in (".yaml", ".yml"):
            return load_yaml(text)
        return load_json(text)
    except DuplicateKeyError as err:
        raise ConfigError(err.reason, file=str(path), key=".".join(map(str, err.path))) from None
    except ValueError as err:
        raise ConfigError(f"malformed splits file: {err}", file=str(path)) from None
    except Exception as err:  # yaml.YAMLError
        raise ConfigError(f"malformed splits file: {str(err).splitlines()[0]}", file=str(path)) from None


def _devkit_splits(version: str) -> dict[str, list[str]] | None:
    """Official scene splits from nuscenes-devkit (``splits: official``); None when it is not installed."""
    try:
        from nuscenes.utils.splits import create_splits_scenes  # type: ignore[import-not-found]
    except Exception:
        return None
    scenes = create_splits_scenes(verbose=False)
    wanted = {"v1.0-trainval": ("train", "val"), "v1.0-test": ("test",), "v1.0-mini": ("mini_train", "mini_val")}.get(version)
    if wanted is None:
        return None
    return {name.replace("mini_", ""): list(scenes[name]) for name in wanted}
