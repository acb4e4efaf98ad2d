"""The plugin registry: datasets, view synthesizers and BEV models found through entry points.

A plugin is a class registered under an entry point of one of the groups in :data:`KINDS`::

    [project.entry-points."vrkit.bev_models"]
    mymodel = "my_package.model:MyModel"

Discovery reads installed metadata only; nothing is imported until a plugin is first used
(:meth:`Registry.get`), and the imported class is cached. A plugin that fails to import, or that is
not a subclass of its kind's base class, raises :class:`~vrkit.errors.PluginLoadError` naming the
kind, name, target, distribution and cause, and never affects the other plugins.

Decisions (documented here because plugin authors rely on them):

- **Classes only.** An entry point must name a concrete subclass of the kind's base class
  (:class:`~vrkit.interfaces.DatasetAdapter`, :class:`~vrkit.interfaces.ViewSynthesizer`,
  :class:`~vrkit.interfaces.BEVModel`), not a factory function: the toolkit reads class-level
  declarations (``example_options()``, ``image_stride``, ``requires_fit``, ``renders_any_rig``)
  without building an instance, and validates recipe options against the constructor signature.
  A factory is easily turned into a subclass whose ``__init__`` does the work.
- **Conflicts are reported at use.** Two *different* third-party distributions registering one
  ``(kind, name)`` make that name unusable: :meth:`Registry.get` raises
  :class:`~vrkit.errors.PluginConflictError` naming both, while :meth:`Registry.entries` still
  lists both (status ``error: ...``) so ``vrkit plugins`` shows the conflict instead of crashing.
  ``"distribution:name"`` picks one provider explicitly. The same distribution seen twice (a
  duplicate ``sys.path`` entry) counts once.
- **First-party names stay first-party.** When a third-party distribution also registers a name
  that vrkit itself provides (``lss``), the plain name keeps meaning vrkit's plugin, so shipped
  recipes keep working; using it prints one warning line naming the other distribution, which is
  reached as ``"distribution:name"``.
- **Blocking.** ``VRKIT_DISABLE_PLUGINS=name1,kind:name2,distribution:name3`` disables plugins
  (like pytest's ``-p no:name``): they are listed with status ``disabled`` and cannot be loaded.
  ``distribution:name`` blocks that provider only.

Example:
    >>> from importlib.metadata import EntryPoint
    >>> reg = Registry([EntryPoint("boring", "vrkit.testing.boring:BoringBEVModel", "vrkit.bev_models")])
    >>> reg.names("bev_models")
    ['boring']
"""

from __future__ import annotations

import difflib
import functools
import importlib.metadata as metadata
import inspect
import os
import re
import sys
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

from vrkit.errors import ConfigError, PluginConflictError, PluginLoadError, PluginNotFoundError

__all__ = [
    "KINDS",
    "DISABLE_ENV",
    "PluginInfo",
    "Registry",
    "default_registry",
    "get_plugin",
    "create_plugin",
    "plugin_names",
]

#: Plugin kind -> entry-point group.
KINDS: dict[str, str] = {
    "datasets": "vrkit.datasets",
    "synthesizers": "vrkit.synthesizers",
    "bev_models": "vrkit.bev_models",
    "exporters": "vrkit.exporters",
}

#: Environment variable listing blocked plugins, comma separated, each ``name`` or ``kind:name``.
DISABLE_ENV = "VRKIT_DISABLE_PLUGINS"

IN_PROCESS = "<in-process>"
UNKNOWN_DIST = "<unknown>"

_BASES = {"datasets": "DatasetAdapter", "synthesizers": "ViewSynthesizer", "bev_models": "BEVModel", "exporters": "Exporter"}
_GROUP_TO_KIND = {group: kind for kind, group in KINDS.items()}


def base_class(kind: str) -> type:
    """The interface class plugins of ``kind`` must subclass (imported on demand)."""
    _check_kind(kind)
    # Imported lazily: listing plugins must not pay for torch, and vrkit.interfaces never imports us.
    from vrkit import interfaces

    return getattr(interfaces, _BASES[kind])


@dataclass(frozen=True)
class PluginInfo:
    """What the registry knows about one plugin, from metadata and from any load attempt.

    ``status`` is ``"not loaded"``, ``"ok"``, ``"disabled"`` or ``"error: <first line of the cause>"``.
    ``distribution`` is the distribution's name (``"<in-process>"`` for :meth:`Registry.register`,
    ``"<unknown>"`` for an entry point without one).
    """

    kind: str
    name: str
    target: str
    distribution: str
    version: str
    status: str = "not loaded"

    @property
    def provider(self) -> str:
        """``distribution==version`` (just the distribution when the version is unknown)."""
        return f"{self.distribution}=={self.version}" if self.version else self.distribution


class _Entry:
    """One registration: metadata plus the loaded object or the load error (mutable, private)."""

    __slots__ = ("kind", "name", "target", "distribution", "version", "entry_point", "obj", "error")

    def __init__(self, kind, name, target, distribution, version, entry_point=None, obj=None):
        self.kind, self.name, self.target = kind, name, target
        self.distribution, self.version = distribution, version
        self.entry_point, self.obj, self.error = entry_point, obj, None

    @property
    def provider(self) -> str:
        return f"{self.distribution}=={self.version}" if self.version else self.distribution

    def describe(self) -> str:
        return f"{self.kind} plugin {self.name!r} ({self.target} from {self.provider})"


class Registry:
    """Plugins of every kind, discovered from entry points and registered in process.

    Args:
        entry_points: entry points to use instead of the installed metadata (tests inject
            ``importlib.metadata.EntryPoint`` objects); those whose group is not one of
            :data:`KINDS`' groups are ignored. ``None`` reads the installed metadata.
        disabled: blocked plugins (``name`` or ``kind:name``); ``None`` reads
            ``$VRKIT_DISABLE_PLUGINS``.

    Example:
        >>> from vrkit.testing.boring import BoringBEVModel
        >>> reg = Registry([])
        >>> reg.register("bev_models", "boring", BoringBEVModel)
        >>> reg.get("bev_models", "boring") is BoringBEVModel
        True
    """

    def __init__(
        self,
        entry_points: Iterable[metadata.EntryPoint] | None = None,
        *,
        disabled: Iterable[str] | None = None,
    ) -> None:
        if entry_points is None:
            entry_points = [ep for group in KINDS.values() for ep in metadata.entry_points(group=group)]
        if disabled is None:
            disabled = os.environ.get(DISABLE_ENV, "").split(",")
        self._disabled = {d.strip() for d in disabled if d and d.strip()}
        self._warned: set[tuple[str, str]] = set()  # (kind, name) whose first-party precedence was announced
        # (kind, name) -> providers; a list because two distributions may claim one name.
        self._entries: dict[tuple[str, str], list[_Entry]] = {}
        for ep in entry_points:
            kind = _GROUP_TO_KIND.get(ep.group)
            if kind is None:
                continue
            name, version = _distribution_of(ep)
            self._add(_Entry(kind, ep.name, ep.value, name, version, entry_point=ep))

    @classmethod
    def from_paths(cls, paths: Iterable[str | os.PathLike], **kwargs: Any) -> "Registry":
        """A registry of the distributions installed under ``paths`` only (e.g. a ``pip --target`` folder).

        The plugins' code must still be importable (put the folder on ``sys.path``) to be loaded.
        """
        eps = [ep for dist in metadata.distributions(path=[os.fspath(p) for p in paths]) for ep in dist.entry_points]
        return cls(eps, **kwargs)

    # -- discovery ------------------------------------------------------------------------------

    def _add(self, entry: _Entry) -> None:
        providers = self._entries.setdefault((entry.kind, entry.name), [])
        # One distribution found twice (duplicate sys.path entries): the first copy wins, as in
        # importlib's own resolution order.
        for p in providers:
            same_dist = _normalize(p.distribution) == _normalize(entry.distribution)
            if same_dist and (entry.distribution != UNKNOWN_DIST or p.target == entry.target):
                return
        providers.append(entry)

    def _is_disabled(self, kind: str, name: str, distribution: str | None = None) -> bool:
        """Whether ``name`` is blocked (by name or kind:name), or ``distribution``'s provider of it is."""
        if name in self._disabled or f"{kind}:{name}" in self._disabled:
            return True
        if distribution is None:
            return False
        wanted = _normalize(distribution)
        for item in self._disabled:
            prefix, _, blocked = item.rpartition(":")
            if prefix and prefix not in KINDS and blocked == name and _normalize(prefix.split(":")[-1]) == wanted:
                return True
        return False

    def _active(self, kind: str, name: str) -> list[_Entry]:
        """The providers of ``(kind, name)`` that are not blocked."""
        return [p for p in self._entries.get((kind, name), []) if not self._is_disabled(kind, name, p.distribution)]

    def entries(self, kind: str | None = None) -> list[PluginInfo]:
        """Every registered plugin (of ``kind``, if given), sorted by kind and name. Imports nothing."""
        if kind is not None:
            _check_kind(kind)
        out = []
        for (k, name), providers in self._entries.items():
            if kind is not None and k != kind:
                continue
            for entry in providers:
                out.append(
                    PluginInfo(entry.kind, entry.name, entry.target, entry.distribution, entry.version,
                               self._status(entry, providers))
                )
        order = list(KINDS)
        return sorted(out, key=lambda p: (order.index(p.kind), p.name, p.distribution))

    def _status(self, entry: _Entry, providers: list[_Entry]) -> str:
        if self._is_disabled(entry.kind, entry.name, entry.distribution):
            return "disabled"
        active = self._active(entry.kind, entry.name)
        if len(active) > 1:
            first = _first_party(active)
            if first is not None and entry is not first:
                return f"shadowed by {first.provider}: name it {entry.distribution}:{entry.name}"
            if first is None:
                others = ", ".join(p.provider for p in active if p is not entry)
                return f"error: name conflict: also registered by {others}"
        if entry.error is not None:
            return "error: " + _first_line(entry.error)
        return "ok" if entry.obj is not None else "not loaded"

    def names(self, kind: str) -> list[str]:
        """Sorted names of the usable (not disabled) plugins of ``kind``. Imports nothing.

        A name claimed by two distributions is included: using it raises the conflict error.
        """
        _check_kind(kind)
        return sorted(n for (k, n) in self._entries if k == kind and self._active(k, n))

    # -- loading --------------------------------------------------------------------------------

    def _resolve(self, kind: str, name: str) -> _Entry:
        _check_kind(kind)
        dist_filter = None
        if ":" in name:
            dist_filter, name = name.split(":", 1)
        if not self._entries.get((kind, name)):
            raise PluginNotFoundError(self._not_found_message(kind, name))
        providers = self._active(kind, name)
        if not providers:
            raise PluginNotFoundError(f"{kind} plugin {name!r} is disabled by ${DISABLE_ENV}")
        if dist_filter is not None:
            chosen = [p for p in providers if _normalize(p.distribution) == _normalize(dist_filter)]
            if not chosen:
                listed = ", ".join(p.distribution for p in providers)
                raise PluginNotFoundError(
                    f"{kind} plugin {name!r} is not provided by distribution {dist_filter!r}; it is provided by {listed}"
                )
            return chosen[0]
        if len(providers) > 1:
            first = _first_party(providers)
            if first is not None:
                others = [p for p in providers if p is not first]
                reach = " or ".join(f"'{p.distribution}:{name}'" for p in others)
                self._warn_once((kind, name), f"vrkit: warning: {kind} plugin {name!r} is vrkit's own; "
                                              f"{', '.join(p.provider for p in others)} also "
                                              f"{'registers' if len(others) == 1 else 'register'} it, reached as {reach}")
                return first
            listed = " and ".join(f"{p.provider} ({p.target})" for p in providers)
            raise PluginConflictError(
                f"{kind} plugin {name!r} is registered by {listed}; uninstall one, block one with "
                f"${DISABLE_ENV}={providers[0].distribution}:{name}, or name one as 'distribution:{name}'"
            )
        return providers[0]

    def _warn_once(self, key: tuple[str, str], message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            print(message, file=sys.stderr)

    def _not_found_message(self, kind: str, name: str) -> str:
        known = self.names(kind)
        msg = f"no {kind} plugin named {name!r}"
        close = difflib.get_close_matches(name, known, n=1)
        msg += f"; did you mean {close[0]!r}? " if close else "; "
        msg += f"known {kind}: {', '.join(known) if known else '(none installed)'}"
        elsewhere = [k for k in KINDS if k != kind and (k, name) in self._entries]
        if elsewhere:
            msg += f" ({name!r} is a plugin of kind {', '.join(elsewhere)})"
        return msg

    def get(self, kind: str, name: str) -> type:
        """The plugin class registered as ``name``, imported on first use and cached.

        ``name`` may be ``"distribution:name"`` to pick one of two conflicting providers.

        Raises:
            PluginNotFoundError: no such (enabled) plugin; the message lists the known names and
                the closest match.
            PluginConflictError: two distributions register ``name``; the message names both.
            PluginLoadError: importing failed or the object is not a concrete subclass of the
                kind's base class; chained from the cause.
        """
        entry = self._resolve(kind, name)
        if entry.obj is not None:
            return entry.obj
        if entry.error is not None:
            raise PluginLoadError(f"{entry.describe()} failed to load: {_first_line(entry.error)}") from entry.error
        try:
            obj = entry.entry_point.load()
            _validate_class(kind, obj)
        except Exception as err:  # a broken plugin must never take the others down
            entry.error = err
            raise PluginLoadError(f"{entry.describe()} failed to load: {_first_line(err)}") from err
        entry.obj = obj
        return obj

    def create(self, kind: str, name: str, **options: Any) -> Any:
        """An instance of plugin ``name`` built with ``options`` (for BEV models include ``grid=``).

        Raises:
            ConfigError: an option the constructor does not accept, or a required one missing; the
                message names the plugin and its accepted parameters.
        """
        cls = self.get(kind, name)
        check_options(cls, options, plugin=f"{kind} plugin {name!r}")
        try:
            return cls(**options)
        except TypeError as err:
            # Only argument-binding errors are the caller's fault; other TypeErrors are plugin bugs.
            if _ARG_ERROR.search(str(err)):
                raise ConfigError(
                    f"{kind} plugin {name!r}: {_first_line(err)}; accepted parameters: {_accepted(cls)}"
                ) from err
            raise

    def register(self, kind: str, name: str, obj: type, *, distribution: str = IN_PROCESS) -> None:
        """Register ``obj`` (a class) as plugin ``name`` of ``kind`` in this process (tests, notebooks).

        Validated immediately, before anything is recorded.

        Raises:
            PluginConflictError: ``name`` is already registered for ``kind``.
            PluginLoadError: ``obj`` is not a concrete subclass of the kind's base class.
        """
        _check_kind(kind)
        if not name or ":" in name:
            raise ConfigError(f"plugin names must be non-empty and contain no ':' (reserved for 'distribution:name'), got {name!r}")
        providers = self._entries.get((kind, name), [])
        if providers:
            listed = ", ".join(f"{p.provider} ({p.target})" for p in providers)
            raise PluginConflictError(f"cannot register {kind} plugin {name!r} from {distribution}: already registered by {listed}")
        target = f"{getattr(obj, '__module__', '?')}:{getattr(obj, '__qualname__', repr(obj))}"
        try:
            _validate_class(kind, obj)
        except Exception as err:
            raise PluginLoadError(f"cannot register {kind} plugin {name!r} ({target}): {_first_line(err)}") from err
        self._entries[(kind, name)] = [_Entry(kind, name, target, distribution, "", obj=obj)]

    def info(self, kind: str, name: str) -> PluginInfo:
        """The :class:`PluginInfo` of one plugin (imports nothing)."""
        entry = self._resolve(kind, name)
        return PluginInfo(entry.kind, entry.name, entry.target, entry.distribution, entry.version,
                          self._status(entry, self._entries[(entry.kind, entry.name)]))


# -- module-level conveniences --------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def default_registry() -> Registry:
    """The registry of installed plugins, built once per process.

    Tests that change ``sys.path`` or ``$VRKIT_DISABLE_PLUGINS`` call ``default_registry.cache_clear()``.
    """
    return Registry()


def get_plugin(kind: str, name: str) -> type:
    """``default_registry().get(kind, name)``."""
    return default_registry().get(kind, name)


def create_plugin(kind: str, name: str, **options: Any) -> Any:
    """``default_registry().create(kind, name, **options)``."""
    return default_registry().create(kind, name, **options)


def plugin_names(kind: str) -> list[str]:
    """``default_registry().names(kind)``."""
    return default_registry().names(kind)


def check_options(cls: type, options: dict[str, Any], *, plugin: str | None = None, supplied: Sequence[str] = ()) -> None:
    """Raise :class:`ConfigError` when ``cls(**options)`` would not bind to the constructor.

    The message names the offending option, the closest accepted one and all accepted parameters,
    less ``supplied``: those the caller sets itself (a BEV model's ``grid``), which a recipe may
    not, so listing them as accepted would invite a refused option.
    """
    label = plugin or cls.__name__
    try:
        sig = inspect.signature(cls)
    except (TypeError, ValueError):  # builtins or C extensions without a signature: let the call decide
        return
    params = sig.parameters
    takes_any = any(p.kind is p.VAR_KEYWORD for p in params.values())
    named = [n for n, p in params.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    if not takes_any:
        for key in options:
            if key not in named:
                close = difflib.get_close_matches(key, [n for n in named if n not in supplied], n=1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                raise ConfigError(f"{label}: unknown option {key!r}; {hint}accepted parameters: {_accepted(cls, supplied)}",
                                  key=key)
    missing = [
        n for n, p in params.items()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.default is p.empty and n not in options
    ]
    if missing:
        raise ConfigError(f"{label}: missing required option(s) {', '.join(missing)}; accepted parameters: "
                          f"{_accepted(cls, supplied)}")
    for key, value in options.items():
        p = params.get(key)
        wanted = _simple_types(p.annotation) if p is not None else None
        if wanted is not None and value is not None and not _is_a(value, wanted):
            names = " or ".join(t.__name__ for t in wanted)
            raise ConfigError(f"{label}: option {key!r} must be {names} (the constructor says {p.annotation}); got {value!r}", key=key)
    validate = getattr(cls, "validate_options", None)
    if callable(validate):  # a plugin's own checks of its option values, before any stage runs
        try:
            validate(dict(options))
        except ConfigError as err:
            raise ConfigError(f"{label}: {err.message}", key=err.key) from None


_SIMPLE = {"int": int, "float": float, "bool": bool, "str": str}
_NUMERIC_TEXT = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _simple_types(annotation: Any) -> tuple[type, ...] | None:
    """``(int,)`` for an annotation ``int``, ``"int | None"`` or ``Optional[int]``; None for anything richer."""
    if isinstance(annotation, type) and annotation in _SIMPLE.values():
        return (annotation,)
    if not isinstance(annotation, str):
        return None
    text = annotation.strip()
    if text.startswith("Optional[") and text.endswith("]"):
        text = text[len("Optional["):-1]
    parts = [t.strip() for t in text.split("|") if t.strip() != "None"]
    if not parts or any(t not in _SIMPLE for t in parts):
        return None
    return tuple(_SIMPLE[t] for t in parts)


def _is_a(value: Any, wanted: tuple[type, ...]) -> bool:
    for t in wanted:
        if t is bool and isinstance(value, bool):
            return True
        if t is int and isinstance(value, int) and not isinstance(value, bool):
            return True
        if t is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return True
        if t is str and isinstance(value, str):
            return True
        # YAML reads 1e-3 as text: a number written so is still a number
        if t in (int, float) and isinstance(value, str) and _NUMERIC_TEXT.match(value.strip()):
            return True
    return False


# -- helpers --------------------------------------------------------------------------------------

_ARG_ERROR = re.compile(r"unexpected keyword argument|missing \d+ required|takes \d+ positional|got multiple values")


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        close = difflib.get_close_matches(str(kind), list(KINDS), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown plugin kind {kind!r}{hint} Expected one of {', '.join(KINDS)}", key="kind")


def _validate_class(kind: str, obj: Any) -> None:
    base = base_class(kind)
    if not isinstance(obj, type):
        raise TypeError(f"{obj!r} is a {type(obj).__name__}, expected a subclass of vrkit.interfaces.{base.__name__}")
    if not issubclass(obj, base):
        raise TypeError(f"{obj.__qualname__} is not a subclass of vrkit.interfaces.{base.__name__}")
    if inspect.isabstract(obj):
        missing = ", ".join(sorted(getattr(obj, "__abstractmethods__", ())))
        raise TypeError(f"{obj.__qualname__} does not implement the abstract method(s) {missing}")


def _accepted(cls: type, supplied: Sequence[str] = ()) -> str:
    try:
        params = inspect.signature(cls).parameters.values()
    except (TypeError, ValueError):
        return "(unknown)"
    shown = []
    for p in params:
        if p.name in supplied:
            continue
        if p.kind is p.VAR_KEYWORD:
            shown.append(f"**{p.name}")
        elif p.kind is p.VAR_POSITIONAL:
            continue
        else:
            shown.append(p.name if p.default is p.empty else f"{p.name}={p.default!r}")
    return ", ".join(shown) if shown else "(none)"


def _distribution_of(ep: metadata.EntryPoint) -> tuple[str, str]:
    """(name, version) of the distribution behind ``ep``; a broken METADATA must not break discovery."""
    dist = getattr(ep, "dist", None)
    if dist is None:
        return UNKNOWN_DIST, ""
    try:
        return str(dist.name or UNKNOWN_DIST), str(dist.version or "")
    except Exception:
        return UNKNOWN_DIST, ""


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0]}" if text else type(err).__name__


#: The distribution whose plugin names win a conflict with a third-party one.
FIRST_PARTY = "vrkit"


def _first_party(providers: list) -> Any:
    """The one first-party provider among ``providers``, or None."""
    first = [p for p in providers if _normalize(p.distribution) == FIRST_PARTY]
    return first[0] if len(first) == 1 else None


def _normalize(dist: str) -> str:
    # PEP 503 normalisation, so "My_Pkg" and "my-pkg" are one distribution.
    return re.sub(r"[-_.]+", "-", dist).lower()
