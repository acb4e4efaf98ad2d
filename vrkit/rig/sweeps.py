"""Viewpoint sweeps: a recipe's ``{pitch: {from: -20, to: 20, step: 4}}`` turned into target rigs.

Recipe units are degrees (yaw, pitch, roll) and metres (height, depth, lateral); a
:class:`SweepPoint` carries its deltas in code units (radians, metres) and a name in recipe units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from vrkit.errors import ConfigError
from vrkit.rig import _parse
from vrkit.rig.rig import RigSpec, deltas_to_code, format_deltas

__all__ = ["SweepPoint", "expand_sweep", "apply_sweep", "sweep_values"]

# Grid values are rounded to this many decimals, so -0.4 + 2 * 0.2 is 0.0 and not 5.55e-17.
_DECIMALS = 9


@dataclass(frozen=True)
class SweepPoint:
    """One point of a sweep: ``name`` in recipe units (``pitch-8_height+0.40``), ``deltas`` in
    code units (radians, metres), ready for ``RigSpec.perturb(**point.deltas)``."""

    name: str
    deltas: dict[str, float] = field(default_factory=dict)


def sweep_values(spec: Any, *, file: str | None = None, key: str | None = None) -> list[float]:
    """The values of one swept key, in recipe units.

    ``{from: a, to: b, step: s}`` gives ``a, a + s, ...`` up to ``b`` inclusive when ``b`` is on the
    grid (to 1e-9 of a step); a list gives its items; a single number gives itself.
    """
    if isinstance(spec, Mapping):
        _parse.check_keys(spec, allowed=("from", "to", "step"), required=("from", "to", "step"), file=file, key=key)
        start = _parse.number(spec["from"], file=file, key=_parse.join(key, "from"))
        stop = _parse.number(spec["to"], file=file, key=_parse.join(key, "to"))
        step = _parse.number(spec["step"], file=file, key=_parse.join(key, "step"))
        if step == 0:
            raise ConfigError("step must be non-zero", file=file, key=_parse.join(key, "step"))
        span = (stop - start) / step
        if span < -1e-9:
            raise ConfigError(
                f"step {step:g} moves away from 'to' ({start:g} -> {stop:g}); use step {-step:g}",
                file=file,
                key=_parse.join(key, "step"),
            )
        count = math.floor(span + 1e-9) + 1
        if count > 10_000:
            raise ConfigError(f"sweep has {count} points; expected at most 10000", file=file, key=key)
        return [round(start + i * step, _DECIMALS) + 0.0 for i in range(count)]
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        return [_parse.number(spec, file=file, key=key)]
    values = _parse.numbers(spec, file=file, key=key)
    if not values:
        raise ConfigError("expected at least one value", file=file, key=key)
    return values


def expand_sweep(spec: Mapping, *, file: str | None = None, key: str | None = "rigs.sweeps[0]") -> list[SweepPoint]:
    """Expand a sweep spec into its points.

    One key sweeps one delta; several keys move together (zipped), so they must have the same
    number of values.

    Example:
        >>> [p.name for p in expand_sweep({"pitch": {"from": -8, "to": 8, "step": 8}})]
        ['pitch-8', 'pitch+0', 'pitch+8']
        >>> [p.name for p in expand_sweep({"pitch": [-8, 8], "height": [-0.4, 0.4]})]
        ['pitch-8_height-0.40', 'pitch+8_height+0.40']
    """
    spec = _parse.mapping(spec, file=file, key=key, what="a mapping of perturbation names to ranges or lists")
    if not spec:
        raise ConfigError("a sweep needs at least one perturbation, e.g. {pitch: {from: -10, to: 10, step: 5}}", file=file, key=key)
    columns = {}
    for name, value in spec.items():
        _parse.delta_name(name, file=file, key=_parse.join(key, str(name)))
        columns[name] = sweep_values(value, file=file, key=_parse.join(key, name))
    counts = {name: len(v) for name, v in columns.items()}
    if len(set(counts.values())) > 1:
        listed = ", ".join(f"{n}: {c}" for n, c in counts.items())
        raise ConfigError(f"keys swept together must have the same number of values, got {listed}", file=file, key=key)
    points = []
    for i in range(next(iter(counts.values()))):
        recipe = {name: values[i] for name, values in columns.items()}
        deltas = deltas_to_code(recipe)
        points.append(SweepPoint(format_deltas(deltas), deltas))
    return points


def apply_sweep(rig: RigSpec, points: Sequence[SweepPoint]) -> list[RigSpec]:
    """One rig per point, named ``"{rig.name}@{point.name}"`` (the zero point too: ``...@pitch+0``)."""
    return [rig.perturb(**point.deltas, name=f"{rig.name}@{point.name}") for point in points]
