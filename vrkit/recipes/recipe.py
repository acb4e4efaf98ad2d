"""Typed, validated recipes: what :func:`vrkit.recipes.load_recipe` returns.

Everything here is a frozen dataclass in code units (radians, metres). The resolved YAML-level
configuration (recipe units, defaults filled in) stays available as :meth:`Recipe.to_dict`.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # vrkit.rig imports torch; the annotations need no import at run time
    from vrkit.rig import RigSpec

from vrkit.cache import stable_hash
from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError
from vrkit.recipes.schema import key_path, origin_of

__all__ = ["PluginRef", "DataSpec", "EvalDataSpec", "Checkpoint", "Experiment", "TrainSpec", "OutputsSpec", "Recipe", "SOURCE"]

#: The label of the source rig in stage ids and results; no target may use it.
SOURCE = "source"


@dataclass(frozen=True)
class PluginRef:
    """A plugin named by a recipe: its kind, registered name, options and provenance.

    ``distribution`` and ``version`` come from the installed metadata and enter stage keys, so
    upgrading a plugin reruns what it produced; so does a data set's ``data_version``, which moves
    between releases. ``cls`` is the loaded class (not compared).
    """

    kind: str
    name: str
    options: dict[str, Any] = field(default_factory=dict)
    distribution: str = ""
    version: str = ""
    cls: type | None = field(default=None, compare=False, repr=False)

    def to_dict(self) -> dict[str, Any]:
        out = {
            "kind": self.kind,
            "name": self.name,
            "options": copy.deepcopy(self.options),
            "distribution": self.distribution,
            "version": self.version,
        }
        data_version = getattr(self.cls, "data_version", "")
        if data_version:  # only where a plugin declares one, so other plugins keep their keys
            out["data_version"] = str(data_version)
        return out

    @property
    def label(self) -> str:
        """How messages name the plugin: as registered, with its distribution
        (``bev_models plugin 'lss' from vrkit``)."""
        provider = self.distribution if self.distribution and not self.distribution.startswith("<") else ""
        return f"{self.kind} plugin {self.name!r}" + (f" from {provider}" if provider else "")

    def create(self, **extra: Any) -> Any:
        """An instance built with the recipe's options plus ``extra`` (e.g. ``grid=`` for models)."""
        if self.cls is None:
            from vrkit.registry import default_registry

            return default_registry().create(self.kind, self.name, **self.options, **extra)
        return self.cls(**self.options, **extra)


@dataclass(frozen=True)
class EvalDataSpec:
    """``data.test``: the data set models are evaluated on when it is not the one they train on."""

    adapter: PluginRef
    split: str = "test"
    train_split: str = "train"


@dataclass(frozen=True)
class DataSpec:
    """Where frames come from: ``adapter`` for training; ``test`` (if set) for evaluation and oracles.

    Without ``test``, everything comes from ``adapter``: training from ``train_split``, evaluation
    from ``test_split``, oracles from the targets' ``train_split``.
    """

    adapter: PluginRef
    train_split: str = "train"
    test_split: str = "test"
    test: EvalDataSpec | None = None
    #: Held-out training-town split of the adapter serving the target rigs, for choices test data
    #: must not make (the NVS fraction per target); None: no such choice is made.
    val_split: str | None = None

    @property
    def options(self) -> dict[str, Any]:
        return self.adapter.options

    @property
    def cross_domain(self) -> bool:
        """True when models are evaluated on another data set than they train on."""
        return self.test is not None

    def adapter_for(self, domain: str) -> PluginRef:
        """The adapter of ``domain``: ``"train"`` (what the source model trains on) or ``"eval"``."""
        return self.test.adapter if domain == "eval" and self.test is not None else self.adapter

    def split_for(self, domain: str, role: str) -> str:
        """The split of ``role`` (``"train"``, ``"test"`` or ``"val"``) in ``domain``."""
        if role == "val":
            if self.val_split is None:
                raise ConfigError("the recipe has no data.val_split")
            return self.val_split
        if domain == "eval" and self.test is not None:
            return self.test.train_split if role == "train" else self.test.split
        return self.train_split if role == "train" else self.test_split


@dataclass(frozen=True)
class Checkpoint:
    """``model.checkpoint``: a weights file and the SHA-256 of its bytes (what stage keys hash)."""

    path: Path
    sha256: str


@dataclass(frozen=True)
class Experiment:
    """One experiment of the recipe.

    Args:
        kind: ``source``, ``source_star``, ``extrinsic_aug``, ``nvs`` or ``oracle``.
        name: unique, readable; used in stage ids and results.
        targets: names of the target rigs it evaluates on (resolved from ``'all'``).
        synthesizer: the key of ``Recipe.synthesizers`` (nvs only).
        fractions: fractions of the source training frames transformed (nvs only).
        multi_rig: one model for all targets (nvs only).
        bounds: ``{axis: (min, max)}`` radians of random rotation (extrinsic_aug only).
        train: the effective training settings (the recipe's, with this experiment's overrides).
        model_of: the experiment whose model a preview predicts the IoU of; None: a source model
            (preview only).
        measure: a preview also evaluates its model on each target's own frames (preview only).
        holes: how a preview shows the model the synthesized views' holes, one of
            :data:`vrkit.data.holes.HOLE_FILLS` (preview only).
    """

    kind: str
    name: str
    targets: tuple[str, ...]
    synthesizer: str | None = None
    fractions: tuple[float, ...] = ()
    multi_rig: bool = False
    bounds: dict[str, tuple[float, float]] | None = None
    train: "TrainSpec | None" = None
    model_of: str | None = None
    measure: bool = False
    holes: str = "nearest"

    def to_dict(self) -> dict[str, Any]:
        extra = {"model_of": self.model_of, "measure": self.measure, "holes": self.holes} if self.kind == "preview" else {}
        return {**extra,
            "kind": self.kind,
            "name": self.name,
            "targets": list(self.targets),
            "synthesizer": self.synthesizer,
            "fractions": list(self.fractions),
            "multi_rig": self.multi_rig,
            "bounds": None if self.bounds is None else {k: list(v) for k, v in self.bounds.items()},
            "train": None if self.train is None else self.train.to_dict(),
        }


@dataclass(frozen=True)
class TrainSpec:
    """Training hyper-parameters (see :data:`vrkit.recipes.schema.RECIPE` for each field's meaning)."""

    batch_size: int = 8
    optimizer: str = "adamw"
    lr: float = 1e-3
    weight_decay: float = 1e-7
    schedule: str = "cosine"
    loss: str = "bce"
    pos_weight: float = 2.0
    max_steps: int = 1000
    gradient_clip_val: float | None = None
    num_workers: int = 0
    image_size: tuple[int, int] | None = None
    augment: bool = False
    flip: bool = False

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["image_size"] = None if self.image_size is None else list(self.image_size)
        return out


@dataclass(frozen=True)
class OutputsSpec:
    dir: Path
    plots: bool = True
    html: bool = True
    examples: int = 4
    #: The stage store; None: ``<dir>/stages``. Two recipes pointed at one store share the stages
    #: they have in common (same keys) and keep their reports apart.
    stages: Path | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"dir": str(self.dir), "plots": self.plots, "html": self.html, "examples": self.examples,
                "stages": None if self.stages is None else str(self.stages)}


@dataclass(frozen=True)
class Recipe:
    """A validated recipe.

    ``source_rig`` and ``targets`` are :class:`vrkit.rig.RigSpec` values (targets carry their
    ``deltas`` and are named uniquely); ``trainer`` is the plain mapping handed to
    ``lightning.Trainer`` for BEV training, with ``precision: auto`` resolved for this machine
    (:mod:`vrkit.nn.precision`), and ``fit_trainer`` the one view-synthesizer fits get.
    :meth:`to_dict` is the fully resolved configuration (includes merged, ``--set`` applied,
    defaults filled, relative paths made absolute), in recipe units.
    """

    name: str
    seed: int
    data: DataSpec
    source_rig: "RigSpec"
    targets: tuple["RigSpec", ...]
    grid: BEVGrid
    model: PluginRef
    synthesizers: dict[str, PluginRef]
    experiments: tuple[Experiment, ...]
    train: TrainSpec
    trainer: dict[str, Any]
    outputs: OutputsSpec
    checkpoint: Checkpoint | None = None
    min_visibility: float = 0.0
    #: Experiments left out because the recipe evaluates its checkpoint only (``train.max_steps: 0``).
    skipped: tuple[str, ...] = ()
    #: ``(model option, SHA-256)`` of weights files named in the model's options (``pretrained``).
    weight_files: tuple[tuple[str, str], ...] = ()
    path: Path | None = None
    config: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    #: Every trained model, Worldsheet fit and transform runs once per seed; ``seed`` is the first.
    seeds: tuple[int, ...] = ()
    #: ``trainer`` for view-synthesizer fits (they keep float32 under ``precision: auto``); default ``trainer``.
    fit_trainer: dict[str, Any] | None = None
    #: Which file (or ``--set``) set each key path, so that errors raised after loading (a plugin
    #: refusing its options) name where the value came from, not always the top recipe file.
    origins: dict[tuple, str] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not self.seeds:
            object.__setattr__(self, "seeds", (self.seed,))
        if self.fit_trainer is None:
            object.__setattr__(self, "fit_trainer", dict(self.trainer))

    def to_dict(self) -> dict[str, Any]:
        return copy.deepcopy(self.config)

    def file_of(self, key: str) -> str | None:
        """The file (or ``--set``) that set the dotted recipe ``key`` (``"data.options.towns"``):
        the longest prefix of it that one file set, else the recipe's own file."""
        found = origin_of(self.origins, key_path(key) or tuple(key.split(".")))
        return found or (str(self.path) if self.path else None)

    def section_hash(self, name: str) -> str:
        """:func:`vrkit.cache.stable_hash` of one resolved section (``"train"``, ``"rigs"``, ...)."""
        if name not in self.config:
            raise ConfigError(f"unknown recipe section {name!r}; expected one of {', '.join(self.config)}")
        return stable_hash(self.config[name])

    @property
    def target_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.targets)

    def rig(self, label: str) -> "RigSpec":
        """The rig called ``label``: :data:`SOURCE` or a target's name."""
        if label == SOURCE:
            return self.source_rig
        for t in self.targets:
            if t.name == label:
                return t
        raise ConfigError(f"unknown rig {label!r}; expected {SOURCE!r} or one of {', '.join(self.target_names)}")

    def deltas(self, label: str) -> dict[str, float]:
        """The deltas (radians, metres) of rig ``label`` relative to the source rig; zeros dropped."""
        rig, base = self.rig(label), dict(self.source_rig.deltas)
        names = dict.fromkeys([*base, *rig.deltas])
        out = {k: float(rig.deltas.get(k, 0.0)) - float(base.get(k, 0.0)) for k in names}
        return {k: v for k, v in out.items() if abs(v) > 1e-12}

    def experiment(self, name: str) -> Experiment:
        for e in self.experiments:
            if e.name == name:
                return e
        raise ConfigError(f"unknown experiment {name!r}; expected one of {', '.join(e.name for e in self.experiments)}")
