"""The ``vrkit`` command line (see :func:`vrkit.cli.main.main`)."""

from __future__ import annotations

import os
from pathlib import Path

from vrkit.errors import ConfigError


def check_output_folder(path: str | os.PathLike, flag: str = "--out") -> None:
    """Refuse, before any work is done, an output folder that cannot be written.

    A file where the folder should be, a file on its path, or a nearest existing folder this
    process may not write into. Nothing is created: a command that fails later leaves no folder.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{path} is a file, not a folder", key=flag)
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{path} cannot be made: {existing} is a file, not a folder", key=flag)
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot write {path}: no permission to write in {existing}", key=flag)


def parse_frames(text: str, count: int, of: str = "the scene") -> range:
    """The frames ``--frames A:B[:STEP]`` (Python slice syntax) picks of ``count``; refused in one
    line when it is not a slice of integers, has step 0, or picks none (``of`` names what it cut).

    Example:
        >>> parse_frames("1:7:2", 10)
        range(1, 7, 2)
    """
    try:
        parts = [int(p) if p.strip() else None for p in text.split(":")] if text else [None, None]
        if len(parts) > 3:
            raise ValueError
        indices = range(count)[slice(*parts)]
    except ValueError:  # not integers, too many colons, or a step of 0
        raise ConfigError(f"expected --frames A:B or A:B:STEP with integers and a step other than 0, got {text!r}",
                          key="--frames") from None
    if len(indices) == 0 and count > 0:
        raise ConfigError(f"--frames {text!r} selects no frame of the {count} {of} has (0:{count})", key="--frames")
    return indices
