"""``usd``: a user's USD scene export (Omniverse, Isaac Sim, DRIVE Sim style) as a data set.

Every time code of each stage is a frame. Frames are rendered for any rig (or the stages' own
cameras) with :class:`vrkit.render.Renderer`, after :func:`vrkit.render.usd.read_stage` has
converted units and axes, triangulated meshes, read colours, textures, labels and time samples.

Example:
    >>> from vrkit_usd import USDSceneAdapter
    >>> data = USDSceneAdapter(**USDSceneAdapter.example_options())
    >>> frame = data.frames("test")[0]
    >>> sorted(set(frame.boxes.category))
    ['vehicle.car', 'vehicle.truck']
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vrkit.data.frame import Frame
from vrkit.errors import ConfigError, DataError
from vrkit.interfaces import DatasetAdapter
from vrkit.render.frames import FrameEntry, FrameSettings, RenderedFrames, SceneLoader
from vrkit.render.usd import DEFAULT_CATEGORIES, camera_model, read_stage
from vrkit.rig import CameraSpec, RigSpec, load_rig

__all__ = ["USDSceneAdapter", "stage_rig"]

# In the render cache key: frames cached before usd-2 took a prim's first class label only.
VERSION = "usd-2"


def stage_rig(contents, width: int = 352, name: str | None = None) -> RigSpec:
    """The rig of a stage's own camera prims, in the ego frame at the first frame."""
    if not contents.cameras:
        raise DataError(f"{contents.path}: the stage has no camera prims; pass a rig")
    t0 = float(contents.scene.times[0])
    ego = contents.scene.ego.at(t0)
    cams = []
    for cam_name, prim, track in contents.cameras:
        model, w, h = camera_model(prim, width)
        pose = np.linalg.inv(ego) @ track.at(t0)
        pose[3] = (0, 0, 0, 1)
        cams.append(CameraSpec(cam_name, w, h, model, pose))
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        raise DataError(f"{contents.path}: camera prim names must be unique to form a rig, got {names}")
    return RigSpec(name or Path(contents.path).stem, tuple(cams))


class USDSceneAdapter(DatasetAdapter):
    """USD stages as a data set that renders any rig.

    Args:
        path: one stage, served as split ``split``.
        stages: ``{split: [stage paths]}`` instead of ``path``.
        split: the split name for ``path``.
        rig: the source rig; default the first stage's camera prims at ``camera_width`` pixels.
        camera_width: image width for the stage's own cameras.
        categories: label pattern -> box category (default :data:`vrkit.render.usd.DEFAULT_CATEGORIES`).
        ego_prim: the prim carrying the ego pose (default: a prim named ``ego``, else the first
            camera's parent).
        semantic_classes: class names numbered first in ``Frame.semantics`` (stable ids across
            stages); other labels follow in order of appearance.
        frames: ``"A:B"`` or ``"A:B:S"``, which time codes (frame indices) of each stage to serve.
        lidar, lidar_azimuth_steps, label_range, shadows, cache: see
            :class:`vrkit.render.frames.FrameSettings`.
    """

    renders_any_rig = True

    def __init__(
        self,
        path: str | os.PathLike | None = None,
        stages: Mapping[str, Sequence[str | os.PathLike]] | None = None,
        split: str = "test",
        rig: Any = None,
        camera_width: int = 352,
        categories: Mapping[str, str] | None = None,
        ego_prim: str | None = None,
        semantic_classes: Sequence[str] = (),
        frames: str | None = None,
        lidar: bool = True,
        lidar_azimuth_steps: int = 1024,
        label_range: float = 60.0,
        shadows: bool = True,
        cache: bool = True,
    ) -> None:
        if (path is None) == (stages is None):
            raise ConfigError("give either path (one stage) or stages ({split: [paths]})", key="path")
        raw = {split: [path]} if path is not None else dict(stages)
        self.stages: dict[str, list[Path]] = {}
        for name, files in raw.items():
            if isinstance(files, (str, os.PathLike)):
                files = [files]
            if not files:
                raise ConfigError(f"split {name!r} lists no stages", key=f"stages.{name}")
            for f in files:
                if not Path(f).is_file():
                    raise DataError(f"{f}: USD stage not found")
            self.stages[str(name)] = [Path(f).resolve() for f in files]
        self.categories = dict(categories or DEFAULT_CATEGORIES)
        self.ego_prim = ego_prim
        self._classes = tuple(str(c) for c in semantic_classes)
        self.camera_width = int(camera_width)
        self.frame_slice = _parse_slice(frames)
        self.settings = FrameSettings(lidar=lidar, lidar_azimuth_steps=int(lidar_azimuth_steps), label_range=float(label_range), shadows=shadows, cache=cache)
        self._loader = SceneLoader(self._load, keep=2)
        self._rig_spec = rig
        self._rig: RigSpec | None = None

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        from vrkit_usd.example import example_stage

        return {"path": str(example_stage()), "camera_width": 64, "lidar_azimuth_steps": 128}

    def _key(self, path: Path) -> dict:
        st = path.stat()
        return {"path": str(path), "mtime_ns": st.st_mtime_ns, "size": st.st_size, "categories": self.categories, "ego": self.ego_prim,
                "classes": list(self._classes)}

    def _load(self, key: Mapping):
        contents = read_stage(key["path"], categories=key["categories"], ego_prim=key["ego"], class_table=tuple(key["classes"]))
        if not any(o.instance > 0 for o in contents.scene.objects):
            labels = sorted({o.semantic for o in contents.scene.objects if o.semantic})
            raise DataError(
                f"{key['path']}: no labelled objects to make boxes from (labels found: {labels or 'none'}); "
                "label vehicle prims or map their labels with categories="
            )
        return contents

    def splits(self) -> tuple[str, ...]:
        return tuple(self.stages)

    @property
    def semantic_classes(self) -> tuple[str, ...]:
        """Class names of ``Frame.semantics`` ids (id ``k`` is ``semantic_classes[k - 1]``): the
        ``semantic_classes`` option first, then the first stage's other labels. Give the option
        when several stages must share ids."""
        first = next(iter(self.stages.values()))[0]
        contents, _ = self._loader(self._key(first), self.settings.shadows)
        return contents.scene.classes

    def source_rig(self) -> RigSpec:
        if self._rig is None:
            if self._rig_spec is not None:
                self._rig = load_rig(self._rig_spec, key="rig")
            else:
                first = next(iter(self.stages.values()))[0]
                contents, _ = self._loader(self._key(first), self.settings.shadows)
                self._rig = stage_rig(contents, self.camera_width)
        return self._rig

    def frames(self, split: str, rig: RigSpec | None = None) -> Sequence[Frame]:
        self.check_split(split)
        rig = self.check_rig(rig)
        entries = []
        for path in self.stages[split]:
            key = self._key(path)
            contents, _ = self._loader(key, self.settings.shadows)
            times = contents.scene.times
            for k in range(len(times))[self.frame_slice]:
                entries.append(FrameEntry(key, k, float(times[k]), rig, f"{path.stem}/{k:04d}"))
        return RenderedFrames(entries, self._loader, self.settings, "usd", VERSION)


def _parse_slice(text: str | None) -> slice:
    if text is None or text == "":
        return slice(None)
    try:
        parts = [int(p) if p.strip() else None for p in str(text).split(":")]
    except ValueError:
        raise ConfigError(f"expected frames as 'A:B' or 'A:B:S' with integers, got {text!r}", key="frames") from None
    if len(parts) == 1:
        return slice(parts[0], parts[0] + 1)
    if len(parts) > 3:
        raise ConfigError(f"expected frames as 'A:B' or 'A:B:S', got {text!r}", key="frames")
    return slice(*parts)
