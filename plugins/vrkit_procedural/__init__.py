"""``procedural``: seeded driving towns authored as USD stages and rendered for any rig.

Train and validation scenes come from training towns, test scenes from other towns (the paper
trains on one CARLA town and tests on another). Each scene is written as a USD stage (cached),
read back with :func:`vrkit.render.usd.read_stage`, the same path the ``usd`` adapter takes, and
rendered with :class:`vrkit.render.Renderer`.

Example:
    >>> from vrkit_procedural import ProceduralWorld
    >>> world = ProceduralWorld(**ProceduralWorld.example_options())
    >>> frames = world.frames("train")
    >>> frames[0].images.shape[0] == len(world.source_rig().cameras)
    True
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vrkit.cache import cache_root, stable_hash
from vrkit.data.frame import Frame
from vrkit.errors import ConfigError
from vrkit.interfaces import DatasetAdapter
from vrkit.render.frames import FrameEntry, FrameSettings, RenderedFrames, SceneLoader
from vrkit.render.usd import read_stage
from vrkit.rig import RigSpec, load_rig
from vrkit_procedural.town import CLASS_TABLE, SceneSpec, author_scene

__all__ = ["ProceduralWorld", "CLASS_TABLE", "SceneSpec", "scene_stage"]

#: Bump when the generator changes what a town or scene looks like.
VERSION = "procedural-3"

_SPLITS = ("train", "val", "test")


def scene_stage(spec: SceneSpec, rig: RigSpec) -> Path:
    """The cached USD stage of ``spec`` (authored on first use), with ``rig``'s cameras on the ego."""
    key = stable_hash({"scene": spec.to_dict(), "rig": rig.to_dict(), "version": VERSION})
    folder = cache_root() / "procedural" / "stages" / key
    path = folder / "scene.usdc"
    if not path.is_file():
        author_scene(spec, folder, rig)
    return path


class ProceduralWorld(DatasetAdapter):
    """Procedural towns rendered from any rig.

    Args:
        seed: picks the towns and the traffic; the same seed always gives the same frames.
        scenes: scenes per split, e.g. ``{"train": 8, "val": 2, "test": 4}``.
        towns: distinct towns per split group, ``{"train": 1, "test": 1}``; ``val`` uses the
            training towns (held-out drives), ``test`` towns never appear in training.
        frames_per_scene: frames in each scene.
        fps: frame rate (>= 10 so neighbouring frames overlap).
        rig: source rig (preset name, rig file or recipe mapping, see :func:`vrkit.rig.load_rig`).
        image_size: ``(width, height)`` the source rig is resized to.
        blocks: town size in blocks per side.
        moving_vehicles, pedestrians, parked_density: traffic.
        calibration_jitter: ``(degrees, metres)`` standard deviations of a per-scene jitter of
            the source rig's calibration (``(0, 0)``: off). Frames record the jittered rig.
        lidar: simulate the roof lidar (see :class:`FrameSettings`): true, false, or the splits to
            simulate it in (``[train]``: depth supervision for a synthesizer fitted on the
            training frames, without the cost of lidar rays in every test split).
        lidar_azimuth_steps, label_range, shadows, cache: see :class:`FrameSettings`.
    """

    renders_any_rig = True
    data_version = VERSION

    def __init__(
        self,
        seed: int = 0,
        scenes: Mapping[str, int] | None = None,
        towns: Mapping[str, int] | None = None,
        frames_per_scene: int = 40,
        fps: float = 10.0,
        rig: Any = "nuscenes_front",
        image_size: Sequence[int] = (176, 96),
        blocks: int = 3,
        moving_vehicles: int = 14,
        pedestrians: int = 12,
        parked_density: float = 0.55,
        calibration_jitter: Sequence[float] = (0.0, 0.0),
        lidar: bool | Sequence[str] = True,
        lidar_azimuth_steps: int = 1024,
        label_range: float = 60.0,
        shadows: bool = True,
        cache: bool = True,
    ) -> None:
        self.seed = int(seed)
        self.scenes = dict(scenes or {"train": 8, "val": 2, "test": 4})
        for split, n in self.scenes.items():
            if split not in _SPLITS:
                raise ConfigError(f"unknown split {split!r}; expected some of {list(_SPLITS)}", key="scenes")
            if not isinstance(n, int) or n < 0:
                raise ConfigError(f"expected a non-negative number of scenes, got {n!r}", key=f"scenes.{split}")
        self.towns = {"train": 1, "test": 1, **dict(towns or {})}
        for group, n in self.towns.items():  # val drives through the training towns: it has none of its own
            if group not in ("train", "test"):
                raise ConfigError(f"unknown town group {group!r}; expected 'train' or 'test' (val uses the training towns)",
                                  key="towns")
            if not isinstance(n, int) or isinstance(n, bool) or n < 1:
                raise ConfigError(f"expected at least 1 town, got {n!r}", key=f"towns.{group}")
        if frames_per_scene < 1:
            raise ConfigError(f"expected at least 1 frame per scene, got {frames_per_scene}", key="frames_per_scene")
        if fps <= 0:
            raise ConfigError(f"expected a positive frame rate, got {fps}", key="fps")
        if blocks < 1:
            raise ConfigError(f"expected at least 1 block, got {blocks}", key="blocks")
        self.frames_per_scene = int(frames_per_scene)
        self.fps = float(fps)
        w, h = (int(v) for v in image_size)
        self._rig = load_rig(rig, key="rig").resized(w, h)
        self.blocks = int(blocks)
        self.traffic = {"moving_vehicles": int(moving_vehicles), "pedestrians": int(pedestrians), "parked_density": float(parked_density)}
        jitter = tuple(float(v) for v in calibration_jitter)
        if len(jitter) != 2 or min(jitter) < 0:
            raise ConfigError(f"expected [degrees, metres] >= 0, got {list(calibration_jitter)}", key="calibration_jitter")
        self.calibration_jitter = jitter
        if isinstance(lidar, bool):
            self.lidar_splits = tuple(_SPLITS) if lidar else ()
        else:
            if isinstance(lidar, str) or not all(isinstance(v, str) for v in lidar):
                raise ConfigError(f"expected true, false or a list of splits, got {lidar!r}", key="lidar")
            unknown = [v for v in lidar if v not in _SPLITS]
            if unknown:
                raise ConfigError(f"unknown split {unknown[0]!r}; expected some of {list(_SPLITS)}", key="lidar")
            self.lidar_splits = tuple(lidar)
        lidar = bool(self.lidar_splits)  # frames of no split (scene_frames) have lidar where any split has
        self.settings = FrameSettings(lidar=lidar, lidar_azimuth_steps=int(lidar_azimuth_steps), label_range=float(label_range), shadows=shadows, cache=cache)
        self._loader = _LOADER

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {
            "scenes": {"train": 1, "val": 1, "test": 1},
            "frames_per_scene": 2,
            "image_size": (64, 36),
            "blocks": 1,
            "moving_vehicles": 3,
            "pedestrians": 2,
            "lidar_azimuth_steps": 128,
        }

    # -- DatasetAdapter -------------------------------------------------------------------------

    def splits(self) -> tuple[str, ...]:
        return tuple(s for s in _SPLITS if self.scenes.get(s, 0) > 0)

    def source_rig(self) -> RigSpec:
        return self._rig

    @property
    def semantic_classes(self) -> tuple[str, ...]:
        """Semantic class names; ``Frame.semantics`` id ``k`` is ``semantic_classes[k - 1]``."""
        return CLASS_TABLE

    def scene_specs(self, split: str) -> list[SceneSpec]:
        """The scenes of ``split``: their town and traffic seeds."""
        self.check_split(split)
        group = "test" if split == "test" else "train"
        n_towns = self.towns[group]
        base = self.seed * 1000 + (500 if group == "test" else 0)
        offset = {"train": 0, "val": 100, "test": 200}[split]
        return [
            SceneSpec(
                town_seed=base + 1 + k % n_towns,
                scene_seed=offset + k,
                frames=self.frames_per_scene,
                fps=self.fps,
                blocks=self.blocks,
                name=f"{split}-{k:03d}",
                **self.traffic,
            )
            for k in range(self.scenes[split])
        ]

    def scene_rig(self, spec: SceneSpec, rig: RigSpec | None) -> RigSpec:
        """The rig a scene is rendered with: ``rig``, or the source rig with this scene's jitter."""
        if rig is not None and rig != self._rig:
            return rig
        deg, metres = self.calibration_jitter
        if deg == 0 and metres == 0:
            return self._rig
        rng = np.random.default_rng([self.seed, spec.town_seed, spec.scene_seed, 5])
        a = np.radians(rng.normal(0, deg, 3)) if deg else np.zeros(3)
        t = rng.normal(0, metres, 3) if metres else np.zeros(3)
        return self._rig.perturb(yaw=a[0], pitch=a[1], roll=a[2], height=t[0], depth=t[1], lateral=t[2]).renamed(self._rig.name)

    def frames(self, split: str, rig: RigSpec | None = None) -> Sequence[Frame]:
        rig = self.check_rig(rig)
        entries = []
        for spec in self.scene_specs(split):
            entries += self._entries(spec, self.scene_rig(spec, rig))
        settings = dataclasses.replace(self.settings, lidar=split in self.lidar_splits)
        return RenderedFrames(entries, self._loader, settings, "procedural", VERSION)

    def scene_frames(self, spec: SceneSpec | Mapping[str, Any], rig: RigSpec | None = None) -> Sequence[Frame]:
        """The frames of one scene (any town and traffic seed), as seen by ``rig``.

        ``spec`` is a :class:`SceneSpec` or a mapping of its fields (``town_seed``,
        ``scene_seed``, ``frames``, ``fps``, ``blocks``, ...); omitted traffic fields take this
        world's options.
        """
        if not isinstance(spec, SceneSpec):
            fields = {"frames": self.frames_per_scene, "fps": self.fps, "blocks": self.blocks, **self.traffic, **dict(spec)}
            try:
                spec = SceneSpec(**fields)
            except TypeError as err:
                raise ConfigError(f"bad scene fields {sorted(spec)}: {err}", key="scene") from None
        rig = self.check_rig(rig)
        return RenderedFrames(self._entries(spec, self.scene_rig(spec, rig)), self._loader, self.settings, "procedural", VERSION)

    def _entries(self, spec: SceneSpec, rig: RigSpec) -> list[FrameEntry]:
        key = {"spec": spec.to_dict(), "rig": self._rig.to_dict()}
        name = spec.name or f"town{spec.town_seed}-scene{spec.scene_seed}"
        return [FrameEntry(key, k, k / spec.fps, rig, f"procedural-{self.seed}-{name}/{k:04d}") for k in range(spec.frames)]


def _load(key: Mapping) -> Any:
    spec = SceneSpec(**key["spec"])
    rig = RigSpec.from_dict(key["rig"])
    return read_stage(scene_stage(spec, rig), class_table=CLASS_TABLE)


# One loader per process: adapters built from the same options share loaded scenes.
_LOADER = SceneLoader(_load, keep=3)
