"""Reading rig files and recipe fragments: typed look-ups whose errors name the file and key path."""

from __future__ import annotations

import difflib
import math
from typing import Any, Iterable, Mapping

from vrkit.errors import ConfigError

#: Perturbation names, in the order names and tables list them.
DELTA_NAMES = ("yaw", "pitch", "roll", "height", "depth", "lateral")
#: Deltas that are angles: degrees in files and on the CLI, radians in code.
ANGLE_DELTAS = frozenset({"yaw", "pitch", "roll"})


def join(key: str | None, child: str | int) -> str:
    """``join("cameras", 0) == "cameras[0]"``, ``join("cameras[0]", "fx") == "cameras[0].fx"``."""
    if isinstance(child, int):
        return f"{key or ''}[{child}]"
    return f"{key}.{child}" if key else child


def closest(name: str, known: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` when a known name is close to ``name``, else ``""``."""
    match = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.5)
    return f" (did you mean {match[0]!r}?)" if match else ""


def mapping(value: Any, *, file: str | None, key: str | None, what: str = "a mapping") -> Mapping:
    if not isinstance(value, Mapping):
        raise ConfigError(f"expected {what}, got {type(value).__name__} {value!r:.60}", file=file, key=key)
    return value


def check_keys(
    d: Mapping, *, allowed: Iterable[str], required: Iterable[str] = (), file: str | None, key: str | None
) -> None:
    """Refuse unknown keys (suggesting the closest allowed one) and missing required ones."""
    allowed = list(allowed)
    for k in d:
        if k not in allowed:
            raise ConfigError(
                f"unknown key {k!r}{closest(k, allowed)}; expected one of {', '.join(allowed)}",
                file=file,
                key=join(key, str(k)),
            )
    for k in required:
        if k not in d:
            raise ConfigError(f"missing required key {k!r}", file=file, key=key)


def number(value: Any, *, file: str | None, key: str | None, positive: bool = False) -> float:
    """A finite real number (bools refused), optionally > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not _is_numpy_number(value):
        raise ConfigError(f"expected a number, got {type(value).__name__} {value!r:.60}", file=file, key=key)
    out = float(value)
    if not math.isfinite(out):
        raise ConfigError(f"expected a finite number, got {out}", file=file, key=key)
    if positive and out <= 0:
        raise ConfigError(f"expected a positive number, got {out}", file=file, key=key)
    return out


def integer(value: Any, *, file: str | None, key: str | None, positive: bool = False) -> int:
    if isinstance(value, bool) or not (isinstance(value, int) or _is_numpy_integer(value)):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"expected an integer, got {type(value).__name__} {value!r:.60}", file=file, key=key)
    out = int(value)
    if positive and out <= 0:
        raise ConfigError(f"expected a positive integer, got {out}", file=file, key=key)
    return out


def numbers(value: Any, *, length: int | None = None, file: str | None, key: str | None) -> list[float]:
    """A list of finite numbers, of exactly ``length`` items when given."""
    if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__iter__"):
        raise ConfigError(f"expected a list of numbers, got {type(value).__name__} {value!r:.60}", file=file, key=key)
    items = list(value)
    if length is not None and len(items) != length:
        raise ConfigError(f"expected {length} numbers, got {len(items)}", file=file, key=key)
    return [number(v, file=file, key=join(key, i)) for i, v in enumerate(items)]


def string(value: Any, *, file: str | None, key: str | None) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"expected a non-empty string, got {value!r:.60}", file=file, key=key)
    return value


def delta_name(name: Any, *, file: str | None, key: str | None) -> str:
    if name not in DELTA_NAMES:
        raise ConfigError(
            f"unknown perturbation {name!r}{closest(str(name), DELTA_NAMES)}; expected one of {', '.join(DELTA_NAMES)}",
            file=file,
            key=key,
        )
    return name


def _is_numpy_number(value: Any) -> bool:
    import numpy as np

    return isinstance(value, (np.floating, np.integer))


def _is_numpy_integer(value: Any) -> bool:
    import numpy as np

    return isinstance(value, np.integer)
