"""The recipe schema: every field with its type, default, range and help.

The schema is the documentation. ``vrkit run --schema`` prints :func:`schema_reference`, and
the loader validates a recipe against :data:`RECIPE` before anything runs, so an unknown key, a
wrong type or an out-of-range value is one line naming the file, the key path and what was
expected.

A schema is built from small specs (:class:`Int`, :class:`Float`, :class:`Str`, :class:`Bool`,
:class:`ListOf`, :class:`MapOf`, :class:`OneOf`, :class:`Section`, :class:`Tagged`), each of
which checks a value and returns it normalised (defaults filled in, ``"1e-3"`` read as a number).

Units: degrees and metres in recipes (code converts to radians).

Example:
    >>> spec = Section({"lr": Field(Float(min=0, min_open=True), 1e-3, "learning rate")})
    >>> spec.check({}, Context("r.yaml"), ())
    {'lr': 0.001}
"""

from __future__ import annotations

import copy
import difflib
import json
import math
import re
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping, Sequence

from vrkit.data.holes import HOLE_FILLS
from vrkit.errors import ConfigError

__all__ = [
    "REQUIRED",
    "Field",
    "Context",
    "Spec",
    "Bool",
    "Int",
    "Float",
    "Str",
    "AnyValue",
    "ListOf",
    "MapOf",
    "OneOf",
    "Section",
    "Tagged",
    "RECIPE",
    "EXPERIMENT_KINDS",
    "PREVIEWABLE_KINDS",
    "DELTA_NAMES",
    "ROTATION_DELTAS",
    "format_path",
    "closest",
    "schema_reference",
    "iter_fields",
]

Path = tuple  # a key path: ("experiments", 2, "fractions")

#: Rig perturbation names (DESIGN.md): angles in degrees, offsets in metres in recipes.
DELTA_NAMES = ("yaw", "pitch", "roll", "height", "depth", "lateral")
ROTATION_DELTAS = ("yaw", "pitch", "roll")
EXPERIMENT_KINDS = ("source", "source_star", "extrinsic_aug", "nvs", "oracle", "preview")
#: Experiment kinds a preview can predict the IoU of (``model_of``): models that train on source-rig data only.
PREVIEWABLE_KINDS = ("source", "extrinsic_aug", "nvs")

#: Names that end up in stage ids and output paths.
SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+\-@]*$")
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def format_path(path: Sequence[str | int]) -> str:
    """``("experiments", 2, "fractions")`` -> ``"experiments[2].fractions"``."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_\-]*)((?:\[-?\d+\])*)$")
_INDEX = re.compile(r"\[(-?\d+)\]")


def key_path(key: str) -> tuple | None:
    """``"experiments[2].fractions"`` -> ``("experiments", 2, "fractions")``; None if malformed."""
    path: list[str | int] = []
    for segment in key.split("."):
        m = _SEGMENT.match(segment)
        if not m:
            return None
        path.append(m.group(1))
        path.extend(int(i) for i in _INDEX.findall(m.group(2)))
    return tuple(path)


#: What errors name as the "file" of a value set on the command line.
OVERRIDE_FILE = "--set"


def origin_of(origins: Mapping[tuple, str], path: Sequence[str | int]) -> str | None:
    """The file (or ``--set``) that set ``path``: the longest prefix of it found in ``origins``,
    unless a ``--set`` changed a key under it (``--set rigs.source.resize=...`` under the
    ``rigs.source`` of ``base.yaml``): overrides come last, so a message about ``path`` is about
    what the override made of it."""
    path = tuple(path)
    if any(f == OVERRIDE_FILE and len(p) > len(path) and p[:len(path)] == path for p, f in origins.items()):
        return OVERRIDE_FILE
    for n in range(len(path), -1, -1):
        if path[:n] in origins:
            return origins[path[:n]]
    return None


def closest(word: str, candidates: Sequence[str]) -> str | None:
    """The candidate most like ``word`` (difflib), or ``None`` when nothing is close."""
    match = difflib.get_close_matches(str(word), [str(c) for c in candidates], n=1, cutoff=0.5)
    return match[0] if match else None


def _did_you_mean(word: str, candidates: Sequence[str]) -> str:
    best = closest(word, candidates)
    hint = f"; did you mean {best!r}?" if best else ""
    return f"{hint}{'' if best else ';'} expected one of: {', '.join(map(str, candidates))}" if candidates else hint


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _typename(value: Any) -> str:
    return {type(None): "null", dict: "mapping", list: "list", str: "string", bool: "boolean"}.get(
        type(value), type(value).__name__
    )


class _Required:
    def __repr__(self) -> str:
        return "required"


#: Marks a field without a default.
REQUIRED: Any = _Required()


@dataclass
class Context:
    """Where values came from, so errors can name the right file.

    Args:
        file: the recipe file, used when ``origin`` knows nothing better.
        origin: maps a key path to the file (or ``--set``) that set it; the longest known prefix wins.
    """

    file: str | None = None
    origin: Callable[[Path], str | None] | None = None

    def file_of(self, path: Path) -> str | None:
        if self.origin is not None:
            found = self.origin(tuple(path))
            if found:
                return found
        return self.file

    def error(self, path: Path, message: str) -> ConfigError:
        return ConfigError(message, file=self.file_of(path), key=format_path(path) or None)


class Spec:
    """Checks one value. Subclasses implement :meth:`check` and :meth:`describe`."""

    def check(self, value: Any, ctx: Context, path: Path) -> Any:
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError

    def expected(self, value: Any, ctx: Context, path: Path, what: str | None = None) -> ConfigError:
        return ctx.error(path, f"expected {what or self.describe()}, got {_show(value)} ({_typename(value)})")


@dataclass(frozen=True)
class Field:
    """One key of a :class:`Section`.

    Args:
        spec: what the value must be.
        default: used when the key is absent; :data:`REQUIRED` for none; ``None`` makes null legal.
        help: one sentence for the reference; units where relevant.
    """

    spec: Spec
    default: Any = REQUIRED
    help: str = ""


class Bool(Spec):
    def check(self, value, ctx, path):
        if not isinstance(value, bool):
            raise self.expected(value, ctx, path)
        return value

    def describe(self) -> str:
        return "true or false"


def _range_text(lo, hi, lo_open, hi_open) -> str:
    if lo is not None and hi is not None:
        return f" in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if lo is not None:
        return f" {'>' if lo_open else '>='} {lo}"
    if hi is not None:
        return f" {'<' if hi_open else '<='} {hi}"
    return ""


def _in_range(x, lo, hi, lo_open, hi_open) -> bool:
    if lo is not None and (x < lo or (lo_open and x == lo)):
        return False
    if hi is not None and (x > hi or (hi_open and x == hi)):
        return False
    return True


@dataclass(frozen=True)
class Int(Spec):
    min: int | None = None
    max: int | None = None

    def check(self, value, ctx, path):
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise self.expected(value, ctx, path)
        if not _in_range(value, self.min, self.max, False, False):
            raise self.expected(value, ctx, path)
        return value

    def describe(self) -> str:
        return "an integer" + _range_text(self.min, self.max, False, False)


@dataclass(frozen=True)
class Float(Spec):
    """A finite number. YAML 1.1 reads ``1e-3`` as a string; such strings are accepted as numbers."""

    min: float | None = None
    max: float | None = None
    min_open: bool = False
    max_open: bool = False

    def check(self, value, ctx, path):
        if isinstance(value, str) and _NUMBER.match(value.strip()):
            value = float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.expected(value, ctx, path)
        value = float(value)
        if not _in_range(value, self.min, self.max, self.min_open, self.max_open):
            raise self.expected(value, ctx, path)
        return value

    def describe(self) -> str:
        return "a number" + _range_text(self.min, self.max, self.min_open, self.max_open)


@dataclass(frozen=True)
class Str(Spec):
    """A string, optionally one of ``choices`` or a safe name (letters, digits, ``_.+-@``)."""

    choices: tuple[str, ...] | None = None
    safe: bool = False

    def check(self, value, ctx, path):
        if not isinstance(value, str):
            raise self.expected(value, ctx, path)
        if self.choices is not None and value not in self.choices:
            raise ctx.error(path, f"unknown value {value!r}{_did_you_mean(value, self.choices)}")
        if self.safe and not SAFE_NAME.match(value):
            raise self.expected(value, ctx, path)
        return value

    def describe(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        return "a name of letters, digits and _.+-@" if self.safe else "a string"


class AnyValue(Spec):
    """Anything YAML can hold; the consumer (a plugin, Lightning) checks it."""

    def check(self, value, ctx, path):
        return value

    def describe(self) -> str:
        return "any value"


@dataclass(frozen=True)
class ListOf(Spec):
    item: Spec
    min_len: int = 0
    length: int | None = None

    def check(self, value, ctx, path):
        if isinstance(value, tuple):
            value = list(value)
        if not isinstance(value, list):
            raise self.expected(value, ctx, path)
        if self.length is not None and len(value) != self.length:
            raise self.expected(value, ctx, path)
        if len(value) < self.min_len:
            raise self.expected(value, ctx, path)
        return [self.item.check(v, ctx, (*path, i)) for i, v in enumerate(value)]

    def describe(self) -> str:
        if self.length is not None:
            return f"a list of {self.length}, each {self.item.describe()}"
        least = {0: "", 1: "non-empty "}.get(self.min_len, f"at-least-{self.min_len}-item ")
        return f"a {least}list, each item {self.item.describe()}"


@dataclass(frozen=True)
class MapOf(Spec):
    """A mapping from names to values of one spec; ``keys`` restricts the names."""

    value: Spec
    keys: tuple[str, ...] | None = None
    safe_keys: bool = False

    def check(self, value, ctx, path):
        if not isinstance(value, dict):
            raise self.expected(value, ctx, path)
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ctx.error((*path, str(k)), f"expected a string key, got {_show(k)} ({_typename(k)})")
            if self.keys is not None and k not in self.keys:
                raise ctx.error((*path, k), f"unknown key {k!r}{_did_you_mean(k, self.keys)}")
            if self.safe_keys and not SAFE_NAME.match(k):
                raise ctx.error((*path, k), "expected a name of letters, digits and _.+-@")
            out[k] = self.value.check(v, ctx, (*path, k))
        return out

    def describe(self) -> str:
        keys = f" (keys: {', '.join(self.keys)})" if self.keys else ""
        return f"a mapping of names to {self.value.describe()}{keys}"


@dataclass(frozen=True)
class OneOf(Spec):
    """The first alternative that accepts the value wins (alternatives must be distinguishable by type)."""

    options: tuple[Spec, ...]

    def check(self, value, ctx, path):
        errors = []
        for option in self.options:
            try:
                return option.check(value, ctx, path)
            except ConfigError as err:
                errors.append(err)
        # A value of the right shape that fails deeper down gets the deeper, more precise error.
        deep = [e for e in errors if e.key != (format_path(path) or None)]
        if deep:
            raise deep[0]
        raise self.expected(value, ctx, path)

    def describe(self) -> str:
        return " or ".join(o.describe() for o in self.options)


@dataclass(frozen=True)
class Section(Spec):
    """A mapping with a fixed set of keys, each a :class:`Field`. Unknown keys are refused."""

    fields: Mapping[str, Field]
    help: str = ""

    def check(self, value, ctx, path):
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise self.expected(value, ctx, path)
        for k in value:
            if k not in self.fields:
                raise ctx.error((*path, str(k)), f"unknown key {str(k)!r}{_did_you_mean(str(k), list(self.fields))}")
        out = {}
        for name, f in self.fields.items():
            sub = (*path, name)
            if name in value and value[name] is not None:
                v = value[name]
            elif name in value:  # an explicit null is legal only where null is the default
                if f.default is not None:
                    raise f.spec.expected(None, ctx, sub)
                v = None
            elif f.default is REQUIRED:
                raise ctx.error(sub, f"missing required key; expected {f.spec.describe()}")
            else:
                v = copy.deepcopy(f.default)
            out[name] = None if v is None else f.spec.check(v, ctx, sub)
        return out

    def describe(self) -> str:
        return "a mapping with keys " + ", ".join(self.fields)


@dataclass(frozen=True)
class Tagged(Spec):
    """A mapping whose ``tag`` key picks one of several sections (``kind: nvs``)."""

    tag: str
    variants: Mapping[str, Section]

    def check(self, value, ctx, path):
        if not isinstance(value, dict):
            raise self.expected(value, ctx, path)
        if self.tag not in value:
            raise ctx.error((*path, self.tag), f"missing required key; expected one of {', '.join(self.variants)}")
        kind = Str(choices=tuple(self.variants)).check(value[self.tag], ctx, (*path, self.tag))
        return self.variants[kind].check(value, ctx, path)

    def describe(self) -> str:
        return f"a mapping with {self.tag}: " + " | ".join(self.variants)


# ----------------------------------------------------------------------------------------------
# The recipe

_options = Field(MapOf(AnyValue()), {}, "constructor keyword arguments of the plugin; checked against its signature")
_adapter = Field(Str(), REQUIRED, "registered name of a 'datasets' plugin, e.g. procedural")


def _plugin(kind: str, what: str) -> Section:
    return Section(
        {
            "name": Field(Str(), REQUIRED, f"registered name of a {kind!r} plugin (`vrkit plugins` lists them)"),
            "options": _options,
        },
        help=what,
    )


_pair = ListOf(Float(), length=2)

TRAIN = Section(
    {
        "batch_size": Field(Int(min=1), 8, "frames per optimisation step"),
        "optimizer": Field(Str(choices=("adamw", "adam")), "adamw", "adamw (decoupled weight decay; CVT's) or adam "
                           "(L2 weight decay; LSS's)"),
        "lr": Field(Float(min=0, min_open=True), 1e-3, "peak learning rate"),
        "weight_decay": Field(Float(min=0), 1e-7, "the optimiser's weight decay"),
        "schedule": Field(Str(choices=("constant", "cosine", "onecycle")), "cosine", "learning-rate schedule"),
        "loss": Field(Str(choices=("bce", "focal")), "bce", "per-cell loss on the BEV logits"),
        "pos_weight": Field(Float(min=0, min_open=True), 2.0, "weight of positive cells in the loss"),
        "max_steps": Field(Int(min=0), 1000, "optimisation steps per model (0: evaluate model.checkpoint as it is)"),
        "gradient_clip_val": Field(Float(min=0, min_open=True), None, "clip the gradients' global norm to this "
                                   "(LSS and CVT: 5); default: no clipping"),
        "num_workers": Field(Int(min=0), 0, "data-loader worker processes"),
        "image_size": Field(
            ListOf(Int(min=1), length=2),
            None,
            "[width, height] the images are resized to before the model; default: the rig's size",
        ),
        "augment": Field(Bool(), False, "LSS-style random resize, crop, in-plane rotation and flip of training images "
                         "(intrinsics and labels follow)"),
        "flip": Field(Bool(), False, "mirror half the training samples left to right (images, calibration and labels "
                      "together): twice the scenes at no cost, and no change of viewpoint"),
    }
)

_targets = OneOf((Str(choices=("all",)), ListOf(Str(safe=True), min_len=1)))
_common = {
    "kind": Field(Str(choices=EXPERIMENT_KINDS), REQUIRED, "what to train and evaluate: " + ", ".join(EXPERIMENT_KINDS)),
    "name": Field(Str(safe=True), None, "readable unique name; default: the kind (plus the synthesizer for nvs)"),
    "targets": Field(_targets, "all", "the target rigs this experiment evaluates on: 'all' or a list of target names"),
    "train": Field(
        MapOf(AnyValue(), keys=tuple(TRAIN.fields)),
        {},
        "overrides of the top-level train section for this experiment only, e.g. {max_steps: 400}",
    ),
}

EXPERIMENTS = Tagged(
    "kind",
    {
        "source": Section(dict(_common), help="train on the source rig; evaluate on the source and every target rig"),
        "source_star": Section(
            dict(_common),
            help="the source model evaluated on each target rig's images with the source calibration passed in",
        ),
        "extrinsic_aug": Section(
            {
                **_common,
                "bounds": Field(
                    MapOf(_pair, keys=ROTATION_DELTAS),
                    None,
                    "[min, max] degrees of random camera rotation per axis, applied to extrinsics and boxes "
                    "together; default: the range of the targets' yaw, pitch and roll",
                ),
            },
            help="train on the source rig with random extrinsic rotations; evaluate on the source and every target",
        ),
        "nvs": Section(
            {
                **_common,
                "synthesizer": Field(
                    Str(), None, "a key of `synthesizers`; default: the only one when exactly one is defined"
                ),
                "fractions": Field(
                    ListOf(Float(min=0, max=1, min_open=True), min_len=1),
                    [1.0],
                    "fractions in (0, 1] of the source training frames transformed to the target rig",
                ),
                "multi_rig": Field(
                    Bool(),
                    False,
                    "false: one model per target; true: transformed frames go to rigs drawn across the "
                    "targets and one model serves them all (evaluated on the source rig too)",
                ),
            },
            help="train on source frames partly re-rendered to the target rig by a view synthesizer",
        ),
        "oracle": Section(dict(_common), help="train on frames rendered from each target rig (renderable data only)"),
        "preview": Section(
            {
                **_common,
                "synthesizer": Field(
                    Str(), None, "a key of `synthesizers` that re-renders the source test split into each target rig; "
                    "default: the only one when exactly one is defined"
                ),
                "model_of": Field(
                    Str(safe=True),
                    None,
                    "the experiment whose model is previewed (a source, extrinsic_aug or nvs experiment of one "
                    "fraction, e.g. nvs_worldsheet: the IoU a fine-tuned model would reach); default: the recipe's "
                    "source experiment, or without one a source model of the preview's own (model.checkpoint as it "
                    "is with train.max_steps: 0)",
                ),
                "measure": Field(
                    Bool(),
                    None,
                    "also evaluate the model on each target's own test frames and report the error of the "
                    "prediction; default: true where the evaluation data renders the target rigs, false otherwise "
                    "(then no target-rig data is read at all)",
                ),
                "holes": Field(
                    Str(choices=HOLE_FILLS),
                    "nearest",
                    "how the model sees the pixels the synthesizer could not show (a band at the image edge "
                    "after a pitch): nearest (each takes the colour of the nearest shown pixel) or black (as "
                    "synthesized); a black band reads as a domain gap of its own",
                ),
            },
            help="predict a model's IoU on each target rig from source-rig data alone: the source test split "
                 "re-rendered into the target by a view synthesizer, labels unchanged, scored on all cells and on "
                 "the cells the synthesized views cover",
        ),
    },
)

_target = Section(
    {
        "name": Field(Str(safe=True), None, "unique target name; default: from the deltas, e.g. 'pitch-5'"),
        "rig": Field(
            OneOf((Str(), MapOf(AnyValue()))),
            None,
            "another rig (preset name, rig YAML path relative to the recipe, or inline mapping); default: the source",
        ),
        "perturb": Field(
            MapOf(Float(), keys=DELTA_NAMES),
            {},
            "deltas applied to that rig: yaw, pitch, roll in degrees; height, depth, lateral in metres",
        ),
    },
    help="one explicit target rig",
)

RECIPE = Section(
    {
        "name": Field(Str(safe=True), None, "the experiment's name; default: the recipe file's stem"),
        "seed": Field(Int(min=0), 0, "seed of every random choice (initialisation, frame subsets, augmentation)"),
        "seeds": Field(
            ListOf(Int(min=0), min_len=1),
            None,
            "run every trained model, Worldsheet fit and NVS transform once per seed (e.g. [0, 1, 2]); the "
            "report gives mean, standard deviation and a 95% t-interval per cell; default: [seed]",
        ),
        "data": Field(
            Section(
                {
                    "adapter": _adapter,
                    "options": _options,
                    "train_split": Field(Str(), "train", "split used for training"),
                    "test_split": Field(Str(), "test", "split used for evaluation (unless data.test is set)"),
                    "val_split": Field(
                        Str(),
                        None,
                        "held-out split of the training towns (procedural: `val`) for choices no test frame may "
                        "make: the NVS fraction per target, step counts and learning rates; it is read from the "
                        "adapter that serves the target rigs",
                    ),
                    "test": Field(
                        Section(
                            {
                                "adapter": _adapter,
                                "options": _options,
                                "split": Field(Str(), "test", "split the models are evaluated on"),
                                "train_split": Field(Str(), "train", "split oracles train on (the target rigs' frames of this data)"),
                            },
                        ),
                        None,
                        "evaluate on another data set than the one trained on (the paper trains on real data and "
                        "tests in simulation); it must serve the source and target rigs, and the report states the "
                        "domain gap",
                    ),
                },
            ),
            REQUIRED,
            "where the labelled frames come from",
        ),
        "rigs": Field(
            Section(
                {
                    "source": Field(
                        OneOf((Str(), MapOf(AnyValue()))),
                        REQUIRED,
                        "the rig the training data is taken with: preset name, rig YAML path relative to the "
                        "recipe, or a mapping ({preset: NAME, perturb: {...}, resize: [w, h]} or an inline rig)",
                    ),
                    "targets": Field(ListOf(_target), [], "explicit target rigs"),
                    "sweeps": Field(
                        ListOf(MapOf(AnyValue(), keys=DELTA_NAMES)),
                        [],
                        "each expands to target rigs: {pitch: {from: -8, to: 8, step: 4}} or {pitch: [-2, 2]}; "
                        "several keys in one sweep move together (paired)",
                    ),
                }
            ),
            REQUIRED,
            "the source rig and the target rigs to evaluate on",
        ),
        "grid": Field(
            Section(
                {
                    "x": Field(_pair, [-50.0, 50.0], "[min, max] metres along ego x (forward)"),
                    "y": Field(_pair, [-50.0, 50.0], "[min, max] metres along ego y (left)"),
                    "resolution": Field(Float(min=0, min_open=True), 0.5, "cell size in metres"),
                    "classes": Field(
                        MapOf(ListOf(Str(), min_len=1)),
                        {"vehicle": ["vehicle.*"]},
                        "channel name -> shell patterns matched against box categories",
                    ),
                    "min_visibility": Field(
                        Float(min=0, max=1),
                        0.0,
                        "cells of objects less visible than this (the fraction of the object's pixels the rig "
                        "sees) are left out of the loss and the IoU, as CVT's visibility filter; 0 keeps all. An "
                        "object no camera sees cannot be predicted from images",
                    ),
                }
            ),
            {},
            "the bird's-eye-view grid the model predicts",
        ),
        "model": Field(
            Section(
                {
                    **_plugin("bev_models", "").fields,
                    "checkpoint": Field(
                        Str(),
                        None,
                        "weights to start from: a vrkit model.pt, a Lightning .ckpt of a BEVTask or a plain state "
                        "dict; with train.max_steps: 0 the model is evaluated as it is",
                    ),
                },
                help="the BEV segmentation model",
            ),
            REQUIRED,
            "the BEV model to train",
        ),
        "synthesizers": Field(
            MapOf(_plugin("synthesizers", "a view synthesizer"), safe_keys=True),
            {},
            "name -> view synthesizer plugin; nvs experiments refer to these names",
        ),
        "experiments": Field(ListOf(EXPERIMENTS, min_len=1), REQUIRED, "what to train and evaluate"),
        "train": Field(TRAIN, {}, "training hyper-parameters shared by every experiment"),
        "trainer": Field(
            MapOf(AnyValue()),
            {},
            "keyword arguments passed unchanged to lightning.Trainer (accelerator, devices, strategy, "
            "num_nodes, precision, ...); max_steps belongs to train. precision: auto (vrkit's) trains BEV models "
            "in bf16-mixed where the device computes bfloat16 natively (AMX / AVX512-BF16 CPUs, Ampere+ GPUs), "
            "else 32-true; view-synthesizer fits then keep float32",
        ),
        "outputs": Field(
            Section(
                {
                    "dir": Field(Str(), None, "output folder (relative to the working directory); default: runs/<name>"),
                    "plots": Field(Bool(), True, "write IoU-versus-delta plots"),
                    "html": Field(Bool(), True, "write a self-contained report.html"),
                    "examples": Field(Int(min=0), 4, "example pictures per rig in the report"),
                    "stages": Field(Str(), None, "folder of the stage outputs (default: <dir>/stages); runs of two "
                                    "recipes with one stages folder share the stages they have in common (prepared "
                                    "frames, fits, transforms) and write their reports apart"),
                }
            ),
            {},
            "what the report writes",
        ),
    },
    help="a vrkit recipe; `include: base.yaml` (or a list) merges base recipes first",
)


def iter_fields(spec: Spec = RECIPE, path: Path = ()) -> Iterator[tuple[str, Field]]:
    """Every field of the schema as ``(key path, Field)``, depth first (list items as ``[]``)."""
    if isinstance(spec, Section):
        for name, f in spec.fields.items():
            sub = (*path, name)
            yield format_path(sub), f
            yield from iter_fields(f.spec, sub)
    elif isinstance(spec, Tagged):
        kinds_of: dict[str, list[str]] = {}
        for kind, section in spec.variants.items():
            for name in section.fields:
                kinds_of.setdefault(name, []).append(kind)
        for name, kinds in kinds_of.items():
            f = spec.variants[kinds[0]].fields[name]
            if len(kinds) < len(spec.variants):  # say which kinds take a kind-specific key
                f = Field(f.spec, f.default, f"({', '.join(kinds)} only) {f.help}")
            yield format_path((*path, name)), f
    elif isinstance(spec, ListOf):
        yield from iter_fields(spec.item, (*path[:-1], f"{path[-1]}[]") if path else ("[]",))
    elif isinstance(spec, MapOf) and isinstance(spec.value, Section):
        yield from iter_fields(spec.value, (*path, "<name>"))


def schema_reference() -> str:
    """The recipe reference: one line per field with its type, default and help."""
    lines = [
        "vrkit recipe reference: every key, its type, its default and what it means.",
        "Units: degrees (yaw, pitch, roll) and metres. Paths are relative to the file that names them",
        "(to the working directory when given with --set).",
        "",
        "include: a file name or a list of them; optional",
        "    base recipes merged first, in order (mappings merge key by key; lists and values replace)",
    ]
    for key, f in iter_fields():
        if f.default is REQUIRED:
            default = "required"
        elif f.default is None:
            default = "optional"
        else:
            default = f"default {json.dumps(f.default)}"
        lines.append(f"{key}: {f.spec.describe()}; {default}")
        lines.append(f"    {f.help}")
    lines.append("")
    lines.append("experiments[] by kind:")
    for kind, section in EXPERIMENTS.variants.items():
        extra = [k for k in section.fields if k not in _common]
        lines.append(f"    {kind}: {section.help}" + (f" (keys: {', '.join(extra)})" if extra else ""))
    return "\n".join(lines)
