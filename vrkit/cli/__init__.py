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
