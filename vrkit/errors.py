"""The exceptions vrkit raises for bad input.

Every user-facing failure is a :class:`VrkitError` whose ``str()`` is one line naming the file,
field, frame or plugin at fault and what was expected. The CLI prints that line and exits with
status 2, without a traceback. Each subclass also derives from the built-in exception a caller
would naturally catch (``ValueError``, ``LookupError``, ...), so ``except ValueError`` keeps
working for library users.
"""

from __future__ import annotations

__all__ = [
    "VrkitError",
    "ConfigError",
    "RigError",
    "ShapeError",
    "DataError",
    "PluginError",
    "PluginNotFoundError",
    "PluginLoadError",
    "PluginConflictError",
    "UnsupportedRigError",
    "PluginFailure",
]


class VrkitError(Exception):
    """Root of all errors vrkit raises on purpose. ``str(err)`` is a single line."""

    exit_code: int = 2

    def __str__(self) -> str:  # one line, always: newlines would break the CLI's contract
        return " ".join(super().__str__().split())


class ConfigError(VrkitError, ValueError):
    """A recipe, rig file or option is wrong.

    Args:
        message: what was expected and what was found.
        file: the file the value came from, if any.
        key: the key path inside it, e.g. ``experiments[2].fraction``.
    """

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None):
        self.file, self.key, self.message = file, key, message
        where = ": ".join(part for part in (file, key) if part)
        super().__init__(f"{where}: {message}" if where else message)


class RigError(ConfigError):
    """A camera or rig specification is invalid (bad intrinsics, non-orthonormal rotation, ...)."""


class ShapeError(VrkitError, ValueError):
    """A tensor does not have the documented shape, dtype or device."""


class DataError(VrkitError, ValueError):
    """A data set file, table, token or frame is missing or malformed."""


class UnsupportedRigError(VrkitError, ValueError):
    """An adapter was asked for frames from a rig it cannot produce (e.g. a recorded data set)."""


class PluginError(VrkitError, LookupError):
    """Base of plugin discovery and loading errors."""


class PluginNotFoundError(PluginError):
    """No plugin of that kind is registered under that name."""


class PluginLoadError(PluginError):
    """A registered plugin failed to import or is not the kind of object it claims to be."""


class PluginConflictError(PluginError):
    """Two distributions register the same name for the same kind of plugin."""


class PluginFailure(VrkitError):
    """A plugin misbehaved at run time: it returned what its interface rules out (logits of the
    wrong shape, images outside [0, 1]) or raised an exception that is not a vrkit error. The
    runner names the plugin and the stage, and keeps the full traceback in a log file."""

