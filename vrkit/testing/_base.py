"""Shared pieces of the conformance kit: the error, the named check, and building plugins."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, Callable

__all__ = ["ConformanceError", "BuildError", "Check", "plugin_class", "plugin_label", "build", "build_failure"]


class ConformanceError(AssertionError):
    """A plugin broke one of its interface's contracts.

    The message reads ``"<Kind> <Plugin> should <rule>; found <what happened>"``. It derives from
    ``AssertionError`` so test runners report it as a test failure, not as an error.
    """


class BuildError(ConformanceError):
    """The plugin cannot be built from its ``example_options()``: every check would fail the same
    way, so :func:`vrkit.testing.parametrize_with_checks` reports it once (``check_builds``) and
    skips the other checks of that plugin."""


def build_failure(subject: str, err: BaseException) -> BuildError:
    return BuildError(f"{subject} should build from its example options (example_options() passed to the "
                      f"constructor); found {type(err).__name__}: {err}")


@dataclass(frozen=True)
class Check:
    """One named conformance rule; ``check(plugin)`` runs it and raises :class:`ConformanceError`.

    ``plugin`` is a plugin class or a factory (``functools.partial(cls, **options)``) building one.
    ``options`` are extra keyword arguments the rule needs (e.g. ``grid`` for BEV models).
    """

    name: str
    func: Callable[..., None] = field(repr=False)
    kind: str = ""
    options: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def __call__(self, plugin: Any) -> None:
        self.func(plugin, **self.options)

    def with_options(self, **options: Any) -> "Check":
        return Check(self.name, self.func, self.kind, {**self.options, **options})

    def __str__(self) -> str:
        return self.name


def plugin_class(plugin: Any) -> type | None:
    """The class behind ``plugin`` (a class, or a ``functools.partial`` of one), else ``None``."""
    while isinstance(plugin, functools.partial):
        plugin = plugin.func
    return plugin if isinstance(plugin, type) else None


def plugin_label(plugin: Any) -> str:
    """A short readable name for messages and test ids."""
    cls = plugin_class(plugin)
    if cls is not None:
        return cls.__name__
    return getattr(plugin, "__name__", None) or type(plugin).__name__


def build(plugin: Any, **required: Any) -> Any:
    """Build an instance: a class gets ``example_options()`` (overridden by ``required``); a factory gets ``required``.

    ``example_options()`` may also name ``grid``; ``required`` wins over it.
    """
    if isinstance(plugin, type):
        options = dict(plugin.example_options()) if hasattr(plugin, "example_options") else {}
        options.update(required)
        return plugin(**options)
    if not callable(plugin):
        raise TypeError(f"expected a plugin class or a factory, got {plugin!r}")
    return plugin(**required)


def example_grid(plugin: Any):
    """The grid named by the class's ``example_options()``, if any."""
    cls = plugin if isinstance(plugin, type) else None
    if cls is not None and hasattr(cls, "example_options"):
        return cls.example_options().get("grid")
    return None


def fail(subject: str, should: str, found: str) -> ConformanceError:
    return ConformanceError(f"{subject} should {should}; found {found}")

