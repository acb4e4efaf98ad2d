"""The plugin interfaces. A plugin subclasses one and registers it under an entry point.

``RigSpec`` (in :mod:`vrkit.rig`) is the fourth core abstraction; it is a plain value type, not
a plugin interface. :mod:`vrkit.testing` checks any implementation against these contracts.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, ClassVar, Mapping, Sequence

import torch
from torch import nn

from vrkit._checks import check_finite, check_floating, check_same_device, check_shape
from vrkit.data.bev import BEVGrid
from vrkit.data.frame import Frame
from vrkit.data.labels import LabelDefinition
from vrkit.errors import ConfigError, ShapeError, UnsupportedRigError
from vrkit.rig import RigSpec

__all__ = ["DatasetAdapter", "ViewSynthesizer", "BEVModel", "Exporter"]


class DatasetAdapter(ABC):
    """A source of labelled frames: a recorded data set, a scene export, a procedural world.

    Subclasses take their options as keyword arguments (the recipe's ``data.options``).
    A *renderable* adapter (``renders_any_rig = True``) can produce frames from any rig, which the
    oracle experiment and rendered test sets need; a recorded one serves only its own rig and
    raises :class:`~vrkit.errors.UnsupportedRigError` for others. A recorded data set of several
    viewpoints (``serves_named_rigs = True``, e.g. the paper's benchmark folders) serves each of
    them: :meth:`check_rig` resolves a target by name to the data's exact calibration.
    """

    #: True when ``frames(split, rig)`` accepts any rig, not just :meth:`source_rig`.
    renders_any_rig: ClassVar[bool] = False
    #: True when ``check_rig`` resolves named rigs other than the source to recorded viewpoints.
    serves_named_rigs: ClassVar[bool] = False
    #: Bump when the same options would give other frames (a generator or reader change): the
    #: runner's prepared-data keys hash it, so cached data of the old frames is not reused. The
    #: installed package version, which they also hash, only moves with releases.
    data_version: ClassVar[str] = ""

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        """Options for a small, fast instance: used by :mod:`vrkit.testing` and ``vrkit plugins --check``."""
        return {}

    @classmethod
    def label_definition(cls, options: Mapping[str, Any]) -> LabelDefinition:
        """How an instance built with ``options`` labels its frames: which boxes count and how a
        box fills BEV cells (see :mod:`vrkit.data.labels`). The runner rasterises exactly this on
        the recipe's grid, for training and scoring, and keys prepared labels by it; a class,
        not an instance method, so planning needs no data. Default: every box, by cell centres.
        """
        return LabelDefinition()

    @classmethod
    def validate_options(cls, options: Mapping[str, Any]) -> None:
        """Refuse bad option values before any stage runs (recipe loading calls it); the default
        checks the options that pick the label definition. Overrides should call it too."""
        cls.label_definition(options)

    @abstractmethod
    def splits(self) -> tuple[str, ...]:
        """Names of the splits this data set offers, e.g. ``("train", "val", "test")``."""

    @abstractmethod
    def source_rig(self) -> RigSpec:
        """The rig the data was recorded (or is rendered by default) with."""

    @abstractmethod
    def frames(self, split: str, rig: RigSpec | None = None) -> Sequence[Frame]:
        """The frames of ``split`` as seen by ``rig`` (default: the source rig).

        Returns a sequence (``len`` and integer indexing) that loads lazily: building it must be
        cheap, reading a frame does the work. ``Frame.neighbours`` indices refer to it.
        """

    def check_split(self, split: str) -> None:
        """Raise a one-line error for an unknown split (helper for implementations)."""
        if split not in self.splits():
            raise ConfigError(f"unknown split {split!r}; this data set has {list(self.splits())}", key="split")

    def check_rig(self, rig: RigSpec | None) -> RigSpec:
        """The rig frames of ``rig`` are served with (exact calibration); refuse one this adapter cannot serve.

        Raises:
            UnsupportedRigError: a recorded adapter was asked for a rig it has no data of.
        """
        source = self.source_rig()
        if rig is None or rig == source:
            return source
        if not self.renders_any_rig:
            raise UnsupportedRigError(
                f"{type(self).__name__} serves only its recorded rig {source.name!r}; it cannot produce rig {rig.name!r}"
            )
        return rig


class ViewSynthesizer(ABC):
    """Re-renders a frame taken with one rig as if taken with another (novel view synthesis).

    Camera ``k`` of the target rig is synthesized from camera ``k`` of the frame's rig, so both
    rigs have the same camera names in the same order. Labels live in the ego frame and pass
    through untouched. Pixels the synthesizer cannot fill are False in the output's ``valid``.
    """

    #: True when the synthesizer must be fitted (trained) on frames before use.
    requires_fit: ClassVar[bool] = False

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        """Options for a small, fast instance: used by :mod:`vrkit.testing` and ``vrkit plugins --check``."""
        return {}

    def fit(self, frames: Sequence[Frame], *, trainer: Mapping[str, Any] | None = None) -> None:
        """Train on ``frames`` (with their temporal neighbours); ``trainer`` is Lightning Trainer kwargs.

        Synthesizers that need no fitting accept and ignore this call.
        """
        if self.requires_fit:
            raise NotImplementedError(f"{type(self).__name__} sets requires_fit but does not implement fit()")

    def state_dict(self) -> dict[str, Any]:
        """Fitted state (tensors and plain values), for the runner's cache."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state:
            raise ConfigError(f"{type(self).__name__} has no state to load, got keys {sorted(state)}")

    @abstractmethod
    def synthesize_frame(self, frame: Frame, target: RigSpec) -> Frame:
        """Implementations: return ``frame`` as seen by ``target``, with a ``valid`` mask."""

    def synthesize(self, frame: Frame, target: RigSpec) -> Frame:
        """``frame`` re-rendered into ``target``'s cameras. Checks the request and the result."""
        source_names = [c.name for c in frame.rig.cameras]
        target_names = [c.name for c in target.cameras]
        if source_names != target_names:
            raise ConfigError(
                f"target rig {target.name!r} has cameras {target_names}, expected the frame's {source_names}"
            )
        out = self.synthesize_frame(frame, target)
        if out.rig != target:
            raise ShapeError(f"{type(self).__name__} returned a frame of rig {out.rig.name!r}, expected {target.name!r}")
        if out.valid is None:
            raise ShapeError(f"{type(self).__name__} returned a frame without a valid mask")
        return out


class BEVModel(nn.Module, ABC):
    """A bird's-eye-view segmentation network on a fixed :class:`BEVGrid`.

    Subclasses are constructed as ``Model(grid=grid, **options)`` and implement :meth:`forward`.
    Inputs are checked before ``forward`` runs (by a forward pre-hook), so every model refuses bad
    input with the same one-line errors.

    Shapes:
        - images: ``[B, N, 3, H, W]`` floats in [0, 1], H and W divisible by ``image_stride``
        - intrinsics: ``[B, N, 3, 3]`` pinhole matrices of the (possibly resized) images
        - extrinsics: ``[B, N, 4, 4]`` ``sensor_to_ego``
        - returns logits ``[B, C, X, Y]`` with ``(C, X, Y) == grid.shape``
    """

    #: Image height and width must be multiples of this.
    image_stride: ClassVar[int] = 1

    #: Shell patterns of parameter names that legitimately get no gradient from a forward pass
    #: (e.g. a head used only in another mode); the conformance kit's gradient check skips them.
    unused_parameters: ClassVar[tuple[str, ...]] = ()

    #: Whether ``trainer.precision: auto`` may train this model in bfloat16 mixed precision where
    #: the device has it. A model whose numerics need float32 throughout sets False: ``auto`` then
    #: trains it in ``32-true``, and the conformance kit skips its mixed-precision check. An explicit
    #: ``precision`` in a recipe is the user's choice and still applies.
    mixed_precision: ClassVar[bool] = True

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        """Options for a small, fast instance: used by :mod:`vrkit.testing` and ``vrkit plugins --check``."""
        return {}

    @classmethod
    def required_stride(cls, options: Mapping[str, Any]) -> int:
        """``image_stride`` of an instance built with ``options`` (recipes check image sizes with it)."""
        return cls.image_stride

    @classmethod
    def training_preset(cls, options: Mapping[str, Any]) -> dict[str, Any]:
        """The published optimisation of the network these options build, as recipe defaults.

        Dotted recipe paths to values, e.g. ``{"train.lr": 1e-3, "train.gradient_clip_val": 5.0}``;
        a field the recipe sets explicitly wins. Default: none.
        """
        return {}

    @classmethod
    def options_for_weights(cls, state: Mapping[str, Any]) -> dict[str, Any] | None:
        """Options of this model whose parameters have the keys of ``state``, if the model can tell.

        Used only to word the refusal of a checkpoint that does not fit ("the variant that would
        fit"); the default cannot tell and returns None.
        """
        return None

    def convert_state_dict(self, state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A checkpoint's state dict with its keys mapped onto this model's (a key-mapping loader).

        Override to read checkpoints of another code's layout (e.g. a prefix to strip); the result
        is then loaded strictly. The default returns the keys unchanged.
        """
        return dict(state)

    def __init__(self, grid: BEVGrid) -> None:
        super().__init__()
        if not isinstance(grid, BEVGrid):
            raise ConfigError(f"{type(self).__name__}: grid must be a vrkit.BEVGrid, got {type(grid).__name__}")
        self.grid = grid
        self.register_forward_pre_hook(_check_bev_inputs)

    @abstractmethod
    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, C, X, Y]``."""


def _check_bev_inputs(module: BEVModel, args: tuple) -> None:
    if len(args) != 3:
        raise ShapeError(f"{type(module).__name__}: expected (images, intrinsics, extrinsics), got {len(args)} arguments")
    images, intrinsics, extrinsics = args
    dims = check_shape(images, ["B", "N", 3, "H", "W"], "images")
    check_shape(intrinsics, [dims["B"], dims["N"], 3, 3], "intrinsics", dims)
    check_shape(extrinsics, [dims["B"], dims["N"], 4, 4], "extrinsics", dims)
    for name, x in (("images", images), ("intrinsics", intrinsics), ("extrinsics", extrinsics)):
        check_floating(x, name)
    check_finite(intrinsics, "intrinsics")
    check_finite(extrinsics, "extrinsics")
    check_same_device({"images": images, "intrinsics": intrinsics, "extrinsics": extrinsics})
    s = module.image_stride
    if dims["H"] % s or dims["W"] % s:
        raise ShapeError(
            f"{type(module).__name__}: image size {dims['W']}x{dims['H']} must be divisible by the stride {s}"
        )


class Exporter(ABC):
    """Writes frames as a data set in another format, so training code outside vrkit can use them.

    Subclasses take their options as keyword arguments (``vrkit export FORMAT:key=value ...``)
    and implement :meth:`export`. The output must appear atomically: write to a temporary
    folder and rename it, so an interrupted export leaves nothing half-written.
    """

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        """Options for a small, fast instance: used by :mod:`vrkit.testing` and ``vrkit plugins --check``."""
        return {}

    @abstractmethod
    def export(
        self, splits: Mapping[str, Sequence[Frame]], out: str | os.PathLike, *, overwrite: bool = False, progress: bool = False
    ) -> Path:
        """Write ``{split name: frames}`` to the folder ``out``; refuse an existing ``out`` unless ``overwrite``."""
