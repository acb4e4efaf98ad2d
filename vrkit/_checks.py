"""Shape and value checks shared by the interfaces; each failure is a one-line ShapeError."""

from __future__ import annotations

from typing import Mapping, Sequence

import torch

from vrkit.errors import ShapeError


def check_shape(
    x: object, spec: Sequence[str | int], name: str, dims: dict[str, int] | None = None
) -> dict[str, int]:
    """Check that tensor ``x`` matches ``spec`` and return the sizes bound to named dims.

    ``spec`` items are ints (exact sizes) or names (``"B"``); a name seen before, in this call or
    in ``dims``, must have the same size again.

    Example:
        >>> check_shape(torch.zeros(2, 3, 4), ["B", 3, "W"], "x")
        {'B': 2, 'W': 4}
    """
    bound = dict(dims or {})
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape {_fmt(spec)}, got {type(x).__name__}")
    if x.ndim != len(spec):
        raise ShapeError(f"{name}: expected shape {_fmt(spec)}, got {list(x.shape)}")
    for size, want in zip(x.shape, spec):
        if isinstance(want, int):
            if size != want:
                raise ShapeError(f"{name}: expected shape {_fmt(spec)}, got {list(x.shape)}")
        elif want in bound and bound[want] != size:
            raise ShapeError(f"{name}: expected {want}={bound[want]} in shape {_fmt(spec)}, got {list(x.shape)}")
        else:
            bound[want] = int(size)
    return bound


def check_floating(x: torch.Tensor, name: str) -> None:
    if not x.is_floating_point():
        raise ShapeError(f"{name}: expected a floating-point tensor, got {x.dtype}")


def check_finite(x: torch.Tensor, name: str) -> None:
    if not torch.isfinite(x).all():
        raise ShapeError(f"{name}: expected finite values, found NaN or infinity")


def check_same_device(tensors: Mapping[str, torch.Tensor]) -> None:
    devices = {k: v.device for k, v in tensors.items()}
    if len(set(devices.values())) > 1:
        listed = ", ".join(f"{k} on {d}" for k, d in devices.items())
        raise ShapeError(f"expected all inputs on one device, got {listed}")


def _fmt(spec: Sequence[str | int]) -> str:
    return "[" + ", ".join(str(s) for s in spec) + "]"
