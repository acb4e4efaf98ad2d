"""``vrbench``: the paper's released viewpoint benchmark (CARLA and DRIVE Sim) as a vrkit data set.

Each viewpoint folder of the release is a named rig: :meth:`VRBenchAdapter.viewpoints` maps the
folder name (``pitch-4``, ``yaw16``, ``height15``, ``pitch_height-8_12``, ...;
``camera_front_wide_120fov_7`` for DRIVE Sim) to a :class:`~vrkit.rig.RigSpec` built from the
data's own calibration, whose ``deltas`` (vrkit's signs: pitch + up, yaw + left; radians, metres)
are relative to the source viewpoint (``pitch0``; ``camera_front_wide_120fov_0``).

``frames(split, rig)`` serves any of those rigs. A recipe names its targets after the folders
and gives their deltas (``{name: pitch-4, perturb: {pitch: -4}}``); the adapter accepts a rig whose
name is a viewpoint's and whose deltas agree with the data's to 1e-6, and its frames carry the
data's exact calibration (``frame.rig``), which is what training and evaluation use. A rig with a
wrong sign or unit is refused with an :class:`~vrkit.errors.UnsupportedRigError` saying what the
data says. See ``docs/vrbench.md`` for the layouts and the resolved conventions.

Example:
    >>> from vrkit_vrbench import VRBenchAdapter
    >>> data = VRBenchAdapter(**VRBenchAdapter.example_options())
    >>> sorted(data.viewpoints())[:3]
    ['height15', 'pitch-4', 'pitch0']
    >>> frame = data.frames("test", data.viewpoints()["pitch-4"])[0]
    >>> frame.rig.name, len(frame.boxes) > 0
    ('pitch-4', True)
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.data.labels import LabelDefinition
from vrkit.errors import ConfigError, DataError, UnsupportedRigError
from vrkit.interfaces import DatasetAdapter
from vrkit.rig import RigSpec, format_deltas, rectification_maps, rectify
from vrkit_vrbench import carla as _carla
from vrkit_vrbench import drivesim as _ds
from vrkit_vrbench.common import RELEASED, MISSING_LABELS, FrameEntry, FrameList, image_size, neighbour_map, read_image, released_bev

__all__ = ["VRBenchAdapter", "released_bev", "LAYOUTS"]

VERSION = "vrbench-1"
LAYOUTS = ("auto", "carla", "drivesim")
_DEFAULT_TOWNS = {"train": "town03", "test": "town05"}
_DEFAULT_CATEGORIES = {"automobile": "vehicle.car"}
_TOLERANCE = 1e-6  # radians / metres: how closely a recipe's deltas must match the data's
#: ``bev:`` -> the labels the runner trains and scores on (docs/vrbench.md, "Labels").
LABEL_DEFINITIONS = {"vrkit": LabelDefinition("vrkit"), "released": RELEASED}


class VRBenchAdapter(DatasetAdapter):
    """The paper's CARLA or DRIVE Sim viewpoint data.

    Args:
        root: the CARLA root (viewpoint folders and ``nusccalib.json``) or the DRIVE Sim root
            (``frames/`` and ``sql_template/``).
        layout: ``auto`` (DRIVE Sim when ``root/frames`` and ``root/sql_template`` exist), ``carla``
            or ``drivesim``.
        source: the source viewpoint's folder name; default ``pitch0`` (the folder with no change)
            or ``camera_front_wide_120fov_0``.
        calibration: CARLA: path of ``nusccalib.json``; default ``root/nusccalib.json``.
        towns: CARLA: split -> town folder; default ``{train: town03, test: town05}``.
        cameras: CARLA: cameras to read (the release has ``CAM_FRONT`` only).
        max_frames: split -> at most this many frames per viewpoint (the first ones in file
            order, as the release's ``limit``; the paper evaluates on 5000).
        missing_labels: a frame without a labels entry: ``error`` (one line naming it), ``skip``
            (leave it out; for CARLA this parses every ``info.json`` when listing) or ``empty``.
            An entry with no boxes is a frame without vehicles, not a missing label.
        images: DRIVE Sim: ``auto`` (``rgb_jpeg_rectified`` when present, else the raw f-theta
            images), ``rectified`` or ``raw`` (rectified to ``rectified_fov`` on the fly with
            :func:`vrkit.rig.rectification_maps`; frames get a ``valid`` mask).
        sessions: DRIVE Sim: which sessions (default all under ``frames/``).
        sensor: DRIVE Sim: the camera's name in the session rig.
        rectified_fov: DRIVE Sim: horizontal field of view of the rectified pinhole, degrees.
        max_occlusion: DRIVE Sim: keep boxes with ``occlusion_ratio`` below this (release: 0.5).
        categories: DRIVE Sim: label name -> vrkit category (release: ``{automobile: vehicle.car}``).
        orientation: DRIVE Sim: ``released`` (cuboid orientation x, y, z = yaw, pitch, roll, as the
            release's loader reads them) or ``axes`` (roll, pitch, yaw about x, y, z).
        bev: the BEV labels ``vrkit run`` trains and scores on: ``vrkit`` (cells whose centre a
            box covers, as every vrkit data set) or ``released`` (the released loaders' masks:
            rounded box vertices filled, see :func:`released_bev`).
    """

    renders_any_rig = False
    serves_named_rigs = True  # every viewpoint folder is a named rig (oracles train on its frames)

    def __init__(
        self,
        root: str | os.PathLike,
        layout: str = "auto",
        source: str | None = None,
        calibration: str | os.PathLike | None = None,
        towns: Mapping[str, str] | None = None,
        cameras: Sequence[str] = ("CAM_FRONT",),
        max_frames: Mapping[str, int] | None = None,
        missing_labels: str = "error",
        images: str = "auto",
        sessions: Sequence[str] | None = None,
        sensor: str = _ds.SENSOR,
        rectified_fov: float = 50.0,
        max_occlusion: float = 0.5,
        categories: Mapping[str, str] | None = None,
        orientation: str = "released",
        bev: str = "vrkit",
    ):
        if root is None or not str(root):
            raise ConfigError("expected the path of the downloaded benchmark", key="root")
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise DataError(f"{self.root}: benchmark root not found (root=)")
        if layout not in LAYOUTS:
            raise ConfigError(f"unknown layout {layout!r}; expected one of {', '.join(LAYOUTS)}", key="layout")
        if layout == "auto":
            layout = "drivesim" if (self.root / "frames").is_dir() and (self.root / "sql_template").is_dir() else "carla"
        self.layout = layout
        if missing_labels not in MISSING_LABELS:
            raise ConfigError(f"unknown value {missing_labels!r}; expected one of {', '.join(MISSING_LABELS)}", key="missing_labels")
        if images not in ("auto", "rectified", "raw"):
            raise ConfigError(f"unknown value {images!r}; expected auto, rectified or raw", key="images")
        self.labels = self.label_definition({"bev": bev})
        if orientation not in _ds.ORIENTATIONS:
            raise ConfigError(f"unknown value {orientation!r}; expected one of {', '.join(_ds.ORIENTATIONS)}", key="orientation")
        unknown = [c for c in cameras if c not in _carla.CARLA_CAMERAS]
        if isinstance(cameras, str) or not cameras or unknown:
            raise ConfigError(f"expected a list of cameras among {', '.join(_carla.CARLA_CAMERAS)}, got {cameras!r}", key="cameras")
        if not 0 < float(rectified_fov) < 180:
            raise ConfigError(f"expected degrees in (0, 180), got {rectified_fov!r}", key="rectified_fov")
        self.towns = dict(towns or _DEFAULT_TOWNS)
        self.max_frames = {str(k): int(v) for k, v in (max_frames or {}).items()}
        for split, n in self.max_frames.items():
            if n < 1:
                raise ConfigError(f"expected a positive number of frames, got {n}", key=f"max_frames.{split}")
        self.calibration = Path(calibration).expanduser() if calibration else self.root / "nusccalib.json"
        self.cameras = tuple(cameras)
        self.source_name = source
        self.missing_labels = missing_labels
        self.images = images
        self.sessions = tuple(sessions) if sessions is not None else None
        self.sensor = sensor
        self.rectified_fov = float(rectified_fov)
        self.max_occlusion = float(max_occlusion)
        self.categories = dict(categories or _DEFAULT_CATEGORIES)
        self.orientation = orientation
        self._views: dict[str, dict[str, Any]] | None = None
        self._rigs: dict[str, RigSpec] | None = None
        self._conventions: dict[str, Any] = {}
        self._listing: dict[tuple[str, str], tuple[FrameEntry, ...]] = {}
        self._maps: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self._episode_cache: dict[tuple[str, str], list] = {}

    @classmethod
    def label_definition(cls, options: Mapping[str, Any]) -> LabelDefinition:
        bev = options.get("bev", "vrkit")
        if bev not in LABEL_DEFINITIONS:
            raise ConfigError(f"unknown value {bev!r}; expected one of {', '.join(LABEL_DEFINITIONS)}", key="bev")
        return LABEL_DEFINITIONS[bev]

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        from vrkit_vrbench.example import example_root

        return {"root": str(example_root("carla"))}

    # -- viewpoints -----------------------------------------------------------------------------

    def viewpoints(self) -> dict[str, RigSpec]:
        """Every viewpoint folder as a named rig (the source included), deltas relative to the source."""
        self._scan()
        return dict(self._rigs)

    def conventions(self) -> dict[str, Any]:
        """The signs and units resolved from the data (see ``docs/vrbench.md``)."""
        self._scan()
        return dict(self._conventions)

    def source_rig(self) -> RigSpec:
        self._scan()
        return self._rigs[self.source_name]

    def splits(self) -> tuple[str, ...]:
        if self.layout == "drivesim":
            return ("test",)
        self._scan()
        return tuple(s for s in self.towns if self._views[self.source_name]["towns"].get(s) is not None)

    def resolve_rig(self, rig: RigSpec | None) -> RigSpec:
        """The data's rig for ``rig``: itself, or the viewpoint of its name when its deltas agree.

        Raises:
            UnsupportedRigError: no viewpoint has that name, or the cameras or deltas differ from
                the data's (the message gives the data's deltas).
        """
        rigs = self.viewpoints()
        if rig is None:
            return rigs[self.source_name]
        if not isinstance(rig, RigSpec):
            raise ConfigError(f"expected a vrkit RigSpec or None, got {type(rig).__name__}", key="rig")
        known = rigs.get(rig.name)
        if known is None:
            names = sorted(rigs)
            shown = ", ".join(names[:12]) + (f", ... ({len(names)} in all)" if len(names) > 12 else "")
            raise UnsupportedRigError(f"{self.root}: no viewpoint folder named {rig.name!r}; viewpoints: {shown}")
        if rig == known:
            return known
        if rig.camera_names != known.camera_names:
            raise UnsupportedRigError(
                f"rig {rig.name!r} has cameras {list(rig.camera_names)}, the data's viewpoint has {list(known.camera_names)}"
            )
        keys = set(rig.deltas) | set(known.deltas)
        if any(abs(rig.deltas.get(k, 0.0) - known.deltas.get(k, 0.0)) > _TOLERANCE for k in keys):
            raise UnsupportedRigError(
                f"rig {rig.name!r} has deltas {format_deltas(rig.deltas) or 'none'}, but the data's viewpoint "
                f"{rig.name} has {format_deltas(known.deltas) or 'none'} (vrkit signs: pitch + up, yaw + left; "
                "metres; see docs/vrbench.md)"
            )
        return known

    def check_rig(self, rig: RigSpec | None) -> RigSpec:
        return self.resolve_rig(rig)

    # -- frames ---------------------------------------------------------------------------------

    def frames(self, split: str, rig: RigSpec | None = None) -> FrameList:
        """The frames of viewpoint ``rig`` (default the source) in ``split``; each frame's ``rig``
        is the data's calibration of its episode or session."""
        self.check_split(split)
        name = self.resolve_rig(rig).name
        key = (name, split)
        if key not in self._listing:
            entries = self._carla_entries(name, split) if self.layout == "carla" else self._drivesim_entries(name)
            limit = self.max_frames.get(split)
            if limit is not None and len(entries) > limit:
                entries = _renumber(entries[:limit])
            self._listing[key] = tuple(entries)
        return FrameList(self._listing[key], self._read_carla if self.layout == "carla" else self._read_drivesim)

    def bev_labels(self, frame: Frame, grid) -> torch.Tensor:
        """The released loaders' BEV label of a frame on ``grid`` (see :func:`released_bev`),
        whatever ``bev`` says: for comparisons (``bev`` picks what the runner uses)."""
        return released_bev(frame.boxes, grid)

    # -- scanning -------------------------------------------------------------------------------

    def _scan(self) -> None:
        if self._rigs is not None:
            return
        if self.layout == "carla":
            self._scan_carla()
        else:
            self._scan_drivesim()

    def _scan_carla(self) -> None:
        folders = sorted(p for p in self.root.iterdir() if p.is_dir() and not p.name.startswith((".", "_")))
        if not folders:
            raise DataError(f"{self.root}: no viewpoint folders (expected pitch0, pitch-4, yaw16, ...)")
        named = {p.name: _carla.parse_viewpoint_name(p.name, where=str(p)) for p in folders}
        views: dict[str, dict[str, Any]] = {}
        for p in folders:
            towns = {split: _carla.find_town(p, town) for split, town in self.towns.items()}
            if not any(towns.values()):
                raise DataError(f"{p}: no {' or '.join(self.towns.values())} folder (expected {p.name}/home/carla/<town>/)")
            views[p.name] = {"path": p, "towns": towns, "named": named[p.name]}
        if self.source_name is None:
            zero = [n for n, v in named.items() if not any(v.values())]
            if len(zero) != 1:
                raise DataError(f"{self.root}: expected one folder without a change (pitch0) as the source, found {zero or 'none'}; pass source=")
            self.source_name = zero[0]
        elif self.source_name not in views:
            raise ConfigError(f"no viewpoint folder {self.source_name!r} in {self.root}", key="source")
        if not self.calibration.is_file():
            raise DataError(
                f"{self.calibration}: nusccalib.json not found; it ships with NVlabs/viewpoint-robustness "
                "(put it in the root or pass calibration=)"
            )
        nusc = _carla._load_json(self.calibration)
        if not isinstance(nusc, dict):
            raise DataError(f"{self.calibration}: expected a mapping scene -> cameras")
        self._nusc = nusc
        for name, view in views.items():
            split = next(s for s in self.towns if view["towns"].get(s) is not None)
            episodes = self._episodes(name, split, views)
            if not episodes:
                raise DataError(f"{view['towns'][split]}: no frames NNNN_CC.jpg|png for {', '.join(self.cameras)}")
            first, frames, images = episodes[0]
            view["info"] = first / "info.json"
            view["calib"] = _carla.read_calibration(view["info"])
            view["size"] = image_size(images[frames[0]][0]) if frames else None
            if view["size"] is None:
                raise DataError(f"{first}: no frame has images for every camera {', '.join(self.cameras)}")
        adjusts = {n: v["calib"][1] for n, v in views.items()}
        conv = _carla.resolve_conventions(named, adjusts, camera=self.cameras[0])
        self._conv = conv
        self._conventions = {
            **conv.to_dict(),
            "data_pitch": "CARLA: + looks up (= vrkit)",
            "data_yaw": "CARLA: + turns right (vrkit yaw = -CARLA yaw)",
        }
        self._views = views
        self._source_values = self._values(views[self.source_name], views[self.source_name]["calib"][1])
        self._rigs = {n: self._carla_rig(n, v["calib"], v["size"], where=str(v["info"])) for n, v in views.items()}

    def _values(self, view: Mapping, adjust: Mapping | None) -> dict[str, dict[str, float]]:
        return {c: _carla.viewpoint_values(view["named"], adjust, self._conv, c) for c in self.cameras}

    def _carla_rig(self, name: str, calib: tuple[str, dict | None], size: tuple[int, int], *, where: str) -> RigSpec:
        scene, adjust = calib
        cams_calib = self._nusc.get(scene)
        if not isinstance(cams_calib, Mapping):
            raise DataError(f"{where}: scene_calib {scene!r} is not a scene of {self.calibration}")
        values = self._values(self._views[name], adjust)
        cams = []
        for cam in self.cameras:
            if cam not in cams_calib:
                raise DataError(f"{self.calibration}: scene {scene!r} has no camera {cam}")
            cams.append(_carla.carla_camera(cam, cams_calib[cam], values[cam], *size, where=f"{self.calibration}: {scene}"))
        deltas = _carla.vrkit_deltas(values[self.cameras[0]], self._source_values[self.cameras[0]])
        return RigSpec(name, tuple(cams), deltas)

    def _episodes(self, name: str, split: str, views=None):
        views = views or self._views
        key = (name, split)
        if key not in self._episode_cache:
            town = views[name]["towns"].get(split)
            if town is None:
                raise DataError(f"{views[name]['path']}: viewpoint {name} has no {self.towns[split]} folder for split {split!r}")
            self._episode_cache[key] = _carla.find_episodes(town, self.cameras)
        return self._episode_cache[key]

    def _carla_entries(self, name: str, split: str) -> list[FrameEntry]:
        view = self._views[name]
        entries: list[FrameEntry] = []
        for folder, numbers, images in self._episodes(name, split):
            info = folder / "info.json"
            calib = _carla.read_calibration(info)
            if calib != view["calib"]:
                self._check_episode(name, calib[1], info)
            rig = self._rigs[name] if calib == view["calib"] else self._carla_rig(name, calib, view["size"], where=str(info))
            labelled = _carla.read_boxes(info)
            unseen = sorted(set(labelled) - set(numbers))
            if unseen:  # labelled, but its image is gone: leaving the frame out would be silent
                raise DataError(f"{folder / f'{unseen[0]:04d}_{_carla.CARLA_CAMERAS[self.cameras[0]]:02d}.jpg'}: image "
                                f"missing for frame {unseen[0]} ({info} has its boxes)"
                                + (f"; and {len(unseen) - 1} more frame(s)" if len(unseen) > 1 else ""))
            if self.missing_labels == "skip":
                numbers = [i for i in numbers if i in labelled]
            group = str(folder.relative_to(self.root))
            for k, (i, nb) in enumerate(zip(numbers, neighbour_map(numbers, len(entries)))):
                entries.append(FrameEntry(f"{group}/{i:04d}", group, i, images[i], info, rig, nb))
        return entries

    def _check_episode(self, name: str, adjust: Mapping | None, info: Path) -> None:
        """An episode whose calibration differs from its viewpoint's first must follow the same conventions."""
        own = _carla.resolve_conventions({name: self._views[name]["named"]}, {name: adjust}, camera=self.cameras[0])
        found = {"pitch": own.pitch_sign, "yaw": own.yaw_sign, "height": own.info_height_unit}
        known = {"pitch": self._conv.pitch_sign, "yaw": self._conv.yaw_sign, "height": self._conv.info_height_unit}
        for kind, folders in own.evidence.items():
            if folders and found[kind] != known[kind]:
                raise DataError(
                    f"{info}: its {kind} convention ({found[kind]:g}) differs from the other folders' ({known[kind]:g}); "
                    "info.json against folder name"
                )

    def _read_carla(self, entry: FrameEntry) -> Frame:
        images = self._stack(entry)
        boxes = _carla.read_boxes(entry.labels)
        if entry.index in boxes:
            corners = boxes[entry.index]
            labels = _carla.boxes_from_corners(corners, where=f"{entry.labels}: boxes[{entry.index}]")
        elif self.missing_labels == "empty":
            labels = Boxes3D.empty()
        else:
            raise DataError(
                f"{entry.labels}: no boxes entry for frame {entry.index:04d} ({entry.images[0].name}); "
                "pass missing_labels: skip (leave such frames out) or empty"
            )
        return Frame(images=images, rig=entry.rig, boxes=labels, scene=entry.group, timestamp=float(entry.index),
                     token=entry.token, neighbours=dict(entry.neighbours))

    def _stack(self, entry: FrameEntry) -> torch.Tensor:
        images = torch.stack([read_image(p) for p in entry.images])
        cam = entry.rig.cameras[0]
        if tuple(images.shape[-2:]) != (cam.height, cam.width):
            raise DataError(
                f"{entry.images[0]}: image is {images.shape[-1]}x{images.shape[-2]}, the viewpoint's images are "
                f"{cam.width}x{cam.height}"
            )
        return images

    # -- DRIVE Sim ------------------------------------------------------------------------------

    def _scan_drivesim(self) -> None:
        frames_root = self.root / "frames"
        sessions = self.sessions or tuple(sorted(p.name for p in frames_root.iterdir() if p.is_dir() and not p.name.startswith(".")))
        if not sessions:
            raise DataError(f"{frames_root}: no session folders")
        views: dict[str, dict[str, Any]] = {}
        for session in sessions:
            sdir = frames_root / session
            if not sdir.is_dir():
                raise ConfigError(f"no session folder {sdir}", key="sessions")
            rig_path = self.root / "sql_template" / "session_rigs" / f"{session}.json"
            sensor = _ds.read_rig_sensor(rig_path, self.sensor)
            for cam_dir in sorted(p for p in sdir.iterdir() if p.is_dir() and not p.name.startswith(".")):
                idx = _ds.parse_camera_folder(cam_dir.name, where=str(cam_dir))
                view = views.setdefault(cam_dir.name, {"idx": idx, "sessions": {}})
                image_dir, raw = self._image_dir(cam_dir)
                files = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in (".jpeg", ".jpg", ".png"))
                if not files:
                    raise DataError(f"{image_dir}: no images")
                view["sessions"][session] = {"dir": image_dir, "raw": raw, "files": files, "sensor": sensor,
                                             "rig_path": rig_path, "size": image_size(files[0])}
        if self.source_name is None:
            self.source_name = f"{_ds.CAMERA_FOLDER}_0"
        if self.source_name not in views:
            raise DataError(f"{frames_root}: no source viewpoint folder {self.source_name} (pass source=)")
        self._views = views
        src = _ds.RELEASE_TABLE[views[self.source_name]["idx"]]
        self._rigs = {n: self._drivesim_rig(n, next(iter(v["sessions"])), src) for n, v in views.items()}
        self._conventions = {
            "table_pitch": "DriveWorks: + looks down (right-handed about the rig's +y, left); vrkit pitch = -table pitch",
            "viewpoints": {f"{_ds.CAMERA_FOLDER}_{i}": dict(d) for i, d in _ds.DRIVESIM_VIEWPOINTS.items()},
            "height_unit": "m",
        }

    def _image_dir(self, cam_dir: Path) -> tuple[Path, bool]:
        rect, raw = cam_dir / _ds.RECTIFIED, cam_dir / _ds.RAW
        if self.images in ("auto", "rectified") and rect.is_dir():
            return rect, False
        if self.images in ("auto", "raw") and raw.is_dir():
            return raw, True
        wanted = {"auto": f"{_ds.RECTIFIED} or {_ds.RAW}", "rectified": _ds.RECTIFIED, "raw": _ds.RAW}[self.images]
        raise DataError(f"{cam_dir}: no {wanted} folder")

    def _drivesim_rig(self, name: str, session: str, source_table: tuple[float, float, float]) -> RigSpec:
        view = self._views[name]
        s = view["sessions"][session]
        p, h, d = _ds.RELEASE_TABLE[view["idx"]]
        where = f"{s['rig_path']}: {self.sensor}"
        pose = _ds.sensor_pose(s["sensor"], pitch=p, height=h, depth=d, where=where)
        cam = _ds.rectified_camera(pose, *s["size"], self.rectified_fov, name="CAM_FRONT")
        sp, sh, sd = source_table
        deltas = {"pitch": -math.radians(p - sp), "height": h - sh, "depth": d - sd}
        return RigSpec(name, (cam,), {k: v for k, v in deltas.items() if abs(v) > 1e-12})

    def _drivesim_entries(self, name: str) -> list[FrameEntry]:
        view = self._views[name]
        src = _ds.RELEASE_TABLE[self._views[self.source_name]["idx"]]
        entries: list[FrameEntry] = []
        for session, s in view["sessions"].items():
            rig = self._rigs[name] if session == next(iter(view["sessions"])) else self._drivesim_rig(name, session, src)
            labels_dir = self.root / "sql_template" / "features" / session / name
            have = {p.stem for p in labels_dir.glob("*.json")} if labels_dir.is_dir() else set()
            files = s["files"]
            unseen = sorted(have - {f.stem for f in files})
            if unseen:  # labelled, but its image is gone: leaving the frame out would be silent
                raise DataError(f"{s['dir'] / (unseen[0] + files[0].suffix)}: image missing for frame {unseen[0]} "
                                f"({labels_dir / (unseen[0] + '.json')} has its labels)"
                                + (f"; and {len(unseen) - 1} more frame(s)" if len(unseen) > 1 else ""))
            missing = [f for f in files if f.stem not in have]
            if missing and self.missing_labels == "error":
                raise DataError(
                    f"{labels_dir / (missing[0].stem + '.json')}: no labels for frame {missing[0].name}"
                    + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
                    + "; pass missing_labels: skip (leave such frames out) or empty"
                )
            if self.missing_labels == "skip":
                files = [f for f in files if f.stem in have]
            numbers = [int(f.stem) if f.stem.isdigit() else k for k, f in enumerate(files)]
            group = f"{session}/{name}"
            for f, i, nb in zip(files, numbers, neighbour_map(numbers, len(entries))):
                label = labels_dir / f"{f.stem}.json" if f.stem in have else None
                entries.append(FrameEntry(f"{group}/{f.stem}", group, i, (f,), (label, session, s["raw"]), rig, nb))
        return entries

    def _read_drivesim(self, entry: FrameEntry) -> Frame:
        label, session, raw = entry.labels
        images = torch.stack([read_image(p) for p in entry.images])
        valid = None
        if raw:
            map_x, map_y = self._rect_maps(entry.rig.name, session, entry.rig)
            images, valid = rectify(images, map_x, map_y)
            images = images.clamp(0.0, 1.0)
        else:
            cam = entry.rig.cameras[0]
            if tuple(images.shape[-2:]) != (cam.height, cam.width):
                raise DataError(f"{entry.images[0]}: image is {images.shape[-1]}x{images.shape[-2]}, expected {cam.width}x{cam.height}")
        boxes = (
            _ds.read_labels(label, categories=self.categories, max_occlusion=self.max_occlusion, orientation=self.orientation)
            if label is not None
            else Boxes3D.empty()
        )
        return Frame(images=images, rig=entry.rig, boxes=boxes, scene=session, timestamp=float(entry.index),
                     token=entry.token, valid=valid, neighbours=dict(entry.neighbours))

    def _rect_maps(self, name: str, session: str, rig: RigSpec) -> tuple[np.ndarray, np.ndarray]:
        key = (name, session)
        if key not in self._maps:
            s = self._views[name]["sessions"][session]
            target = rig.cameras[0]
            where = f"{s['rig_path']}: {self.sensor}"
            fisheye = _ds.ftheta_camera(s["sensor"], target.sensor_to_ego, *s["size"], name=target.name, where=where)
            _, map_x, map_y = rectification_maps(fisheye, self.rectified_fov, target.width, target.height)
            self._maps[key] = (map_x, map_y)
        return self._maps[key]


def _renumber(entries: Sequence[FrameEntry]) -> list[FrameEntry]:
    """Entries cut to a prefix: drop neighbours that point past the cut."""
    n = len(entries)
    return [
        FrameEntry(e.token, e.group, e.index, e.images, e.labels, e.rig, {k: v for k, v in e.neighbours.items() if v < n})
        for e in entries
    ]
