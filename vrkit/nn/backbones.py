"""Compact image backbones that train from scratch, selected by name.

No pretrained weights can be downloaded in vrkit's environments, so the backbones here are small
networks meant to be trained from random initialisation, with sizes as options: ``"small"`` for a
laptop CPU, larger presets close to the papers' ResNet-18 and EfficientNet-B0 for GPUs. A user
with their own weights passes ``weights="path/to/file.pt"`` (loaded with ``weights_only=True``).

Example:
    >>> net = build_backbone("resnet", size="small", max_stride=16)
    >>> feats = net(torch.zeros(1, 3, 64, 96))
    >>> [tuple(f.shape[-2:]) for f in feats], net.strides
    ([(16, 24), (8, 12), (4, 6)], (4, 8, 16))
"""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import torch
from torch import nn

from vrkit.errors import ConfigError, DataError
from vrkit.nn.blocks import BasicBlock, ConvNormAct, MBConv

__all__ = ["Backbone", "ResNetBackbone", "EfficientNetBackbone", "BACKBONES", "build_backbone", "load_weights"]


class Backbone(nn.Module):
    """An image encoder returning one feature map per stage.

    Shapes:
        - input: ``[B, 3, H, W]``
        - output: a list with one ``[B, channels[k], H / strides[k], W / strides[k]]`` per stage,
          finest first (sizes round up for odd inputs, like a stride-2 convolution's)
    """

    strides: tuple[int, ...]
    channels: tuple[int, ...]

    def __init__(self, stem: nn.Module, stages: Sequence[nn.Module], channels: Sequence[int]):
        super().__init__()
        self.stem = stem
        self.stages = nn.ModuleList(stages)
        self.channels = tuple(int(c) for c in channels)
        self.strides = tuple(2 ** (k + 2) for k in range(len(stages)))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        out = []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out

    def channels_at(self, stride: int) -> int:
        """Channels of the feature map at ``stride``."""
        return self.channels[self.strides.index(stride)]


def _stage_count(max_stride: int, available: int) -> int:
    if max_stride not in {2 ** (k + 2) for k in range(available)}:
        allowed = [2 ** (k + 2) for k in range(available)]
        raise ConfigError(f"max_stride must be one of {allowed}, got {max_stride}", key="backbone.max_stride")
    return max_stride.bit_length() - 2


class ResNetBackbone(Backbone):
    """ResNet-style encoder: a stride-2 stem, then stages of basic blocks, each halving the size.

    Args:
        widths: stem width followed by one width per stage (strides 4, 8, 16, 32).
        blocks: basic blocks per stage.
        max_stride: the coarsest stage built (4, 8, 16 or 32); later stages are not created.
    """

    PRESETS: Mapping[str, dict[str, tuple[int, ...]]] = {
        "small": {"widths": (16, 16, 32, 64, 128), "blocks": (1, 1, 1, 1)},
        "medium": {"widths": (32, 32, 64, 128, 256), "blocks": (1, 2, 2, 1)},
        # ResNet-18's widths and depths (the stem differs: one stride-2 conv, no max-pool).
        "resnet18": {"widths": (64, 64, 128, 256, 512), "blocks": (2, 2, 2, 2)},
    }

    def __init__(self, widths: Sequence[int] = (16, 16, 32, 64, 128), blocks: Sequence[int] = (1, 1, 1, 1), max_stride: int = 32):
        if len(widths) != len(blocks) + 1:
            raise ConfigError(f"widths needs {len(blocks) + 1} entries (stem + one per stage), got {len(widths)}", key="backbone.widths")
        n = _stage_count(max_stride, len(blocks))
        stem = ConvNormAct(3, widths[0], 3, 2)
        stages = []
        for k in range(n):
            cin, cout = widths[k], widths[k + 1]
            layers = [BasicBlock(cin, cout, 2)] + [BasicBlock(cout, cout) for _ in range(blocks[k] - 1)]
            stages.append(nn.Sequential(*layers))
        super().__init__(stem, stages, widths[1 : n + 1])


class EfficientNetBackbone(Backbone):
    """EfficientNet-style encoder: a stride-2 stem, then stages of MBConv blocks (depthwise + SE).

    Args:
        stem: stem width.
        stages: per stage (strides 4, 8, 16, 32) a list of groups ``(channels, repeats, expand, kernel)``;
            the stage's first block halves the size.
        max_stride: the coarsest stage built.
    """

    PRESETS: Mapping[str, dict[str, Any]] = {
        "small": {"stem": 16, "stages": (((24, 1, 4, 3),), ((32, 1, 4, 3),), ((64, 2, 4, 3),), ((96, 1, 4, 3),))},
        # EfficientNet-B0's channel plan (MBConv1 16 folded into the first stage).
        "b0": {
            "stem": 32,
            "stages": (
                ((16, 1, 1, 3), (24, 2, 6, 3)),
                ((40, 2, 6, 5),),
                ((80, 3, 6, 3), (112, 3, 6, 5)),
                ((192, 4, 6, 5), (320, 1, 6, 3)),
            ),
        },
    }

    def __init__(self, stem: int = 16, stages: Sequence[Sequence[Sequence[int]]] = PRESETS["small"]["stages"], max_stride: int = 32):
        n = _stage_count(max_stride, len(stages))
        modules, channels, cin = [], [], stem
        for k in range(n):
            layers = []
            for g, (cout, repeats, expand, kernel) in enumerate(stages[k]):
                for r in range(repeats):
                    stride = 2 if g == 0 and r == 0 else 1
                    layers.append(MBConv(cin, cout, stride, expand, kernel))
                    cin = cout
            modules.append(nn.Sequential(*layers))
            channels.append(cin)
        super().__init__(ConvNormAct(3, stem, 3, 2, act=nn.SiLU), modules, channels)


#: Backbones selectable by name in a recipe.
BACKBONES: Mapping[str, type[Backbone]] = {"resnet": ResNetBackbone, "efficientnet": EfficientNetBackbone}


def build_backbone(name: str, *, size: str = "small", max_stride: int = 32, weights: str | os.PathLike | None = None, **overrides: Any) -> Backbone:
    """A backbone by name (``"resnet"`` or ``"efficientnet"``), at a preset ``size``.

    Args:
        name: a key of :data:`BACKBONES`.
        size: a preset of that backbone (``ResNetBackbone.PRESETS``, ``EfficientNetBackbone.PRESETS``).
        max_stride: the coarsest feature map needed; deeper stages are not built.
        weights: optional path to a state dict for this backbone (see :func:`load_weights`).
        overrides: constructor arguments replacing the preset's (e.g. ``widths=...``).
    """
    if name not in BACKBONES:
        raise ConfigError(f"unknown backbone {name!r}; expected one of {sorted(BACKBONES)}", key="backbone")
    cls = BACKBONES[name]
    if size not in cls.PRESETS:
        raise ConfigError(f"unknown {name} size {size!r}; expected one of {sorted(cls.PRESETS)}", key="backbone.size")
    net = cls(**{**cls.PRESETS[size], **overrides, "max_stride": max_stride})
    if weights is not None:
        load_weights(net, weights)
    return net


def load_weights(module: nn.Module, path: str | os.PathLike, *, strict: bool = True) -> None:
    """Load a state dict from ``path`` into ``module`` (``torch.load(weights_only=True)``).

    Accepts a bare state dict or a checkpoint holding one under ``"state_dict"``. Keys of modules
    that were not built (stages beyond ``max_stride``) are ignored; any other mismatch is an error.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"{path}: weights file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle errors, truncated files: one line naming the file
        raise DataError(f"{path}: cannot read weights with weights_only=True ({type(err).__name__}: {err})") from None
    if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
        state = state["state_dict"]
    if not isinstance(state, Mapping):
        raise DataError(f"{path}: expected a state dict, got {type(state).__name__}")
    own = module.state_dict()
    built = {k: v for k, v in state.items() if k in own or not k.startswith("stages.")}
    missing = sorted(set(own) - set(built))
    unexpected = sorted(set(built) - set(own))
    if strict and (missing or unexpected):
        raise DataError(f"{path}: weights do not match {type(module).__name__}: missing {missing[:3]}, unexpected {unexpected[:3]}")
    for k in set(built) & set(own):
        if built[k].shape != own[k].shape:
            raise DataError(f"{path}: {k} has shape {list(built[k].shape)}, the model expects {list(own[k].shape)}")
    module.load_state_dict(built, strict=False)
