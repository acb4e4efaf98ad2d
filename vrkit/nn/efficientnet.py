"""EfficientNet trunks from ``efficientnet-pytorch``, the library both published BEV codes build on.

The official LSS and CVT take their image trunk from efficientnet-pytorch (Luke Melas-Kyriazi's
package), so their checkpoints hold its module names (``_conv_stem``, ``_bn0``,
``_blocks.N._depthwise_conv``, ...). Its TensorFlow-style static "same" padding is computed once
for the preset's nominal image size (224 px for B0, 380 px for B4) and applied to every input, so
it is part of the numerics too: vrkit uses the library itself rather than a look-alike, which is
what lets an official checkpoint give the official outputs.

No ImageNet weights can be downloaded on vrkit's own machines. ``pretrained`` is therefore either
``None``/``False`` (random initialisation, see :func:`efficientnet`), a path to a local
efficientnet-pytorch weights file (the state dict of the whole network, as the library's releases
are), or ``True``: the library's usual download, for machines that have internet.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import torch
from torch import nn

from vrkit.errors import ConfigError, DataError

__all__ = ["efficientnet", "efficientnet_stem", "run_blocks", "drop_connect_rate", "channels_last"]


def _library():
    try:
        from efficientnet_pytorch import EfficientNet
    except ImportError:  # a dependency of vrkit; only a broken install lacks it
        raise ConfigError("the reference models need efficientnet-pytorch: pip install efficientnet-pytorch") from None
    return EfficientNet


def efficientnet(name: str, pretrained: bool | str | os.PathLike | None = None, *, key: str = "model.options.pretrained") -> nn.Module:
    """The efficientnet-pytorch network ``name`` (``"efficientnet-b0"``, ...), optionally with ImageNet weights.

    Args:
        name: the library's model name.
        pretrained: ``None``/``False``: random weights (the EfficientNet paper's He-normal
            initialisation and batch-norm statistics of a seeded noise batch); ``True``: download
            the library's ImageNet weights (needs internet); a path: a local weights file, a state
            dict of the whole network, read with ``torch.load(weights_only=True)`` and loaded strictly.
        key: the recipe field named in errors.

    Raises:
        DataError: the weights file is missing, unreadable, or does not fit ``name``.
    """
    EfficientNet = _library()
    if pretrained is True:
        return _channels_last(EfficientNet.from_pretrained(name))
    net = EfficientNet.from_name(name)
    if pretrained in (None, False):
        _init_like_tensorflow_(net)
        _calibrate_batch_norms_(net)
        return _channels_last(net)
    if not isinstance(pretrained, (str, os.PathLike)):
        raise ConfigError(f"expected true, false or the path of an efficientnet-pytorch weights file, got {pretrained!r}", key=key)
    path = os.fspath(pretrained)
    if not os.path.isfile(path):
        raise DataError(f"{path}: {name} weights file not found ({key})")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a foreign pickle or a truncated file: one line naming the file
        raise DataError(f"{path}: cannot read weights with weights_only=True ({type(err).__name__})") from None
    if isinstance(state, Mapping) and isinstance(state.get("state_dict"), Mapping):
        state = state["state_dict"]
    if not isinstance(state, Mapping):
        raise DataError(f"{path}: expected the state dict of an {name}, got {type(state).__name__}")
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if missing or unexpected:
        raise DataError(f"{path}: not {name} weights: missing {missing[:3]}, unexpected {unexpected[:3]}")
    for k, v in own.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise DataError(f"{path}: {k} has shape {list(state[k].shape)}, {name} expects {list(v.shape)}")
    net.load_state_dict(state)
    return _channels_last(net)


def _channels_last(net: nn.Module) -> nn.Module:
    """The trunk made fast: weights in channels-last layout (feed it :func:`channels_last` inputs)
    and torch's fused SiLU instead of the library's two-op "memory-efficient" swish.

    oneDNN's depthwise convolutions, most of an EfficientNet's time, run about 1.5x faster on a
    CPU in this layout (``benchmarks/bench_reference_models.py``); the fused SiLU keeps as little
    for the backward pass (its input) in one kernel instead of five. Both give the same results
    up to float rounding, and the state dict is the same.
    """
    net.set_swish(memory_efficient=False)
    return net.to(memory_format=torch.channels_last)


def channels_last(x: torch.Tensor) -> torch.Tensor:
    """``x`` in channels-last layout (a no-op when it already is)."""
    return x.contiguous(memory_format=torch.channels_last)


def _init_like_tensorflow_(net: nn.Module) -> None:
    """The EfficientNet paper's initialisation (its TensorFlow code): He-normal convolutions (fan-out).

    The library leaves PyTorch's default, which shrinks the signal by about 3x per layer; after
    the trunk's 50-odd layers an untrained network in eval mode barely sees its input. The
    official codes always start from ImageNet weights, so this only matters without them.
    """
    for m in net.modules():
        if isinstance(m, nn.Conv2d):
            # TF's fan-out of a depthwise kernel is k * k (one output per group), not C * k * k.
            fan_out = m.kernel_size[0] * m.kernel_size[1] * m.out_channels // m.groups
            nn.init.normal_(m.weight, 0.0, (2.0 / fan_out) ** 0.5)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


@torch.no_grad()
def _calibrate_batch_norms_(net: nn.Module, seed: int = 0) -> None:
    """Running statistics of a seeded noise batch in every batch norm of an untrained trunk.

    With the default statistics (mean 0, variance 1) an untrained trunk in eval mode shrinks its
    signal about 4x per stage, and after five stages the output no longer depends on the image.
    One forward pass of unit-variance noise (ImageNet-normalised images have unit variance) gives
    each layer statistics of the scale it will see; training replaces them within a few steps.
    """
    norms = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # a plain average: this one batch
    was_training = net.training
    net.train()
    noise = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(seed))
    net.extract_features(noise)
    net.train(was_training)
    for m, momentum in zip(norms, momenta):
        m.momentum = momentum


def efficientnet_stem(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The stem of an efficientnet-pytorch network: conv, batch norm, swish (stride 2)."""
    return net._swish(net._bn0(net._conv_stem(x)))


def drop_connect_rate(net: Any, index: int) -> float:
    """The stochastic-depth rate the library's own forward gives block ``index``: it grows linearly to the global rate."""
    rate = net._global_params.drop_connect_rate or 0.0
    return rate * float(index) / len(net._blocks)


def run_blocks(net: nn.Module, x: torch.Tensor, start: int, stop: int) -> torch.Tensor:
    """Blocks ``start .. stop - 1`` of ``net`` with the library's per-block drop-connect rates.

    Drop-connect only acts in training mode (in eval mode the blocks are deterministic).
    """
    for i in range(start, stop):
        x = net._blocks[i](x, drop_connect_rate=drop_connect_rate(net, i))
    return x
