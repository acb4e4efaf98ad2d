"""Shape and value checks shared by the interfaces; each failure is a one-line ShapeError.

The checks of a plugin's output that both the runner and the conformance kit make
(:func:`logits_problem`, :func:`frame_problem`) live here once and return the :class:`Problem`,
which each of them phrases in its own words.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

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


class Problem(NamedTuple):
    """What a plugin's output should have been and what it was, for each layer to phrase: the
    runner says "<plugin> returned <found>; expected <expected>", the conformance kit says
    "<plugin> should return <expected>; found <found>"."""

    expected: str
    found: str


def logits_problem(out: object, expected_shape: Sequence[int], values: bool = True) -> Problem | None:
    """Why ``out`` is not BEV logits ``[B, C, X, Y] == expected_shape`` (and, with ``values``,
    finite floats), or None."""
    expected = list(expected_shape)
    if not isinstance(out, torch.Tensor):
        return Problem(f"logits [B, C, X, Y] = {expected}", f"a {type(out).__name__}")
    if list(out.shape) != expected:
        return Problem(f"logits [B, C, X, Y] = {expected}", f"logits of shape {list(out.shape)}")
    if values and not out.is_floating_point():
        return Problem("float logits", f"{out.dtype} logits")
    if values and not bool(torch.isfinite(out).all()):
        return Problem("finite logits", "NaN or infinite logits")
    return None


def frame_problem(out: object, target: object, require_valid: bool = False) -> Problem | None:
    """Why ``out`` is not a synthesized frame of rig ``target``: that rig, float images of its size
    in [0, 1], and a bool valid mask ``[N, 1, H, W]`` (optional unless ``require_valid``); or None."""
    from vrkit.data import Frame

    if not isinstance(out, Frame):
        return Problem("a vrkit.data.Frame", f"a {type(out).__name__}")
    if out.rig != target:
        return Problem(f"a frame of the target rig {target.name!r}", f"a frame of rig {out.rig.name!r}")
    n, (w, h) = len(target.cameras), (target.cameras[0].width, target.cameras[0].height)
    if list(out.images.shape) != [n, 3, h, w] or not out.images.is_floating_point():
        return Problem(f"float images [{n}, 3, {h}, {w}]", f"{out.images.dtype} images {list(out.images.shape)}")
    if out.valid is None and require_valid:
        return Problem(f"a bool valid mask [{n}, 1, {h}, {w}]", "no valid mask")
    if out.valid is not None and (out.valid.dtype != torch.bool or list(out.valid.shape) != [n, 1, h, w]):
        return Problem(f"a bool valid mask [{n}, 1, {h}, {w}]", f"a {out.valid.dtype} valid mask {list(out.valid.shape)}")
    lo, hi = out.images.min(), out.images.max()
    if not (0.0 <= float(lo) and float(hi) <= 1.0):  # also false for NaN
        return Problem("images in [0, 1]", f"images with values in [{_shortest(lo)}, {_shortest(hi)}]")
    return None


def _shortest(v: torch.Tensor) -> str:
    """The shortest decimal that reads back as ``v``'s own value: 1.0000001 must not print as 1."""
    x = v.detach().cpu()
    return str(x.numpy()) if x.dtype in (torch.float16, torch.float32, torch.float64) else repr(float(x))
