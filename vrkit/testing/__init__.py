"""The conformance kit: check any vrkit plugin against its interface's contracts.

vrkit's counterpart of scikit-learn's ``check_estimator``. A plugin author writes::

    from vrkit.testing import parametrize_with_checks

    @parametrize_with_checks([MyModel])
    def test_vrkit_conformance(plugin, check):
        check(plugin)

and gets one test per rule (``test_vrkit_conformance[MyModel-check_output_shape]``, ...); a rule
the plugin knowingly breaks is declared with ``expected_failed_checks={"check_name": "reason"}``.
Without pytest, :func:`check_bev_model`, :func:`check_view_synthesizer`,
:func:`check_dataset_adapter` and :func:`check_exporter` run every rule and raise
:class:`ConformanceError` (an ``AssertionError``) with a message ``"<Kind> X should ...; found
..."`` on the first failure. :func:`check_entry_point` checks that a package's entry point
really reaches its plugin (a typo there passes the package's own class-level tests).

A *plugin* here is a class (built with its ``example_options()``) or a factory: a
``functools.partial`` of a class, or any callable (BEV models: ``factory(grid=grid)``;
others: ``factory()``) of one of the four kinds: ``BEVModel``, ``ViewSynthesizer``,
``DatasetAdapter`` or ``Exporter``. The rules and their tolerances are documented in
:mod:`vrkit.testing.bev`, :mod:`vrkit.testing.synthesizer`, :mod:`vrkit.testing.dataset` and
:mod:`vrkit.testing.exporter`.
Small real plugins to test against live in :mod:`vrkit.testing.boring`.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, Mapping

from vrkit.errors import ConfigError

from vrkit.testing._base import BuildError, Check, ConformanceError, plugin_class, plugin_label
from vrkit.testing.bev import BEV_CHECKS, DEFAULT_GRID, bev_inputs, check_bev_model
from vrkit.testing.boring import BoringBEVModel, BoringDataset, BoringSynthesizer, boring_frame, boring_rig
from vrkit.testing.dataset import DATASET_CHECKS, check_dataset_adapter
from vrkit.testing.exporter import EXPORTER_CHECKS, check_exporter
from vrkit.testing.synthesizer import SYNTHESIZER_CHECKS, check_view_synthesizer

__all__ = [
    "Check",
    "ConformanceError",
    "DEFAULT_GRID",
    "bev_inputs",
    "check_bev_model",
    "check_view_synthesizer",
    "check_dataset_adapter",
    "check_exporter",
    "check_plugin",
    "check_entry_point",
    "checks_for",
    "parametrize_with_checks",
    "BoringBEVModel",
    "BoringSynthesizer",
    "BoringDataset",
    "boring_rig",
    "boring_frame",
]

_CHECKS = {"bev_models": BEV_CHECKS, "synthesizers": SYNTHESIZER_CHECKS, "datasets": DATASET_CHECKS, "exporters": EXPORTER_CHECKS}
_RUNNERS: dict[str, Callable[..., None]] = {
    "bev_models": check_bev_model,
    "synthesizers": check_view_synthesizer,
    "datasets": check_dataset_adapter,
    "exporters": check_exporter,
}


def kind_of(obj_or_kind: Any) -> str:
    """The plugin kind (``"bev_models"``, ``"synthesizers"``, ``"datasets"``, ``"exporters"``) of a kind name, class or partial."""
    if isinstance(obj_or_kind, str):
        if obj_or_kind not in _CHECKS:
            raise ConfigError(f"unknown plugin kind {obj_or_kind!r}; expected one of {', '.join(_CHECKS)}", key="kind")
        return obj_or_kind
    from vrkit.interfaces import BEVModel, DatasetAdapter, Exporter, ViewSynthesizer

    cls = plugin_class(obj_or_kind)
    for kind, base in (("bev_models", BEVModel), ("synthesizers", ViewSynthesizer), ("datasets", DatasetAdapter), ("exporters", Exporter)):
        if cls is not None and issubclass(cls, base):
            return kind
    found = f"a subclass of {', '.join(b.__name__ for b in cls.__mro__[1:])}" if cls is not None else f"a {type(obj_or_kind).__name__}"
    raise ConfigError(
        f"{plugin_label(obj_or_kind)} should subclass one of vrkit.interfaces' BEVModel, ViewSynthesizer, "
        f"DatasetAdapter or Exporter (or be a functools.partial of one); found {found}"
    )


def checks_for(obj_or_kind: Any) -> list[Check]:
    """The checks that apply to a plugin class (or partial) or a kind name, in the order they run.

    Example:
        >>> [c.name for c in checks_for("bev_models")][:2]
        ['check_output_shape', 'check_output_dtype']
    """
    return list(_CHECKS[kind_of(obj_or_kind)])


def check_plugin(kind: str, name: str, registry=None) -> None:
    """Load plugin ``name`` of ``kind`` from ``registry`` (default: the installed plugins) and run its checks.

    Raises:
        PluginNotFoundError, PluginConflictError, PluginLoadError: the plugin cannot be loaded.
        ConformanceError: a check failed.
    """
    from vrkit.registry import default_registry

    registry = registry if registry is not None else default_registry()
    cls = registry.get(kind, name)
    _RUNNERS[kind_of(kind)](cls)


def check_entry_point(kind: str, name: str, cls: type | None = None, registry=None) -> type:
    """Check that entry point ``name`` of group ``vrkit.<kind>`` loads, is that kind's plugin
    (and ``cls`` when given), and passes its checks; return the loaded class.

    A package's own ``parametrize_with_checks([MyModel])`` tests the class, not the entry point a
    user's recipe names: a typo in ``pyproject.toml`` passes them. This does not.

    Example:
        >>> check_entry_point("bev_models", "acme", AcmeModel)  # doctest: +SKIP

    Raises:
        ConformanceError: the entry point is missing, loads something else, or its plugin fails a check.
    """
    from vrkit.errors import VrkitError
    from vrkit.registry import default_registry

    kind = kind.removeprefix("vrkit.")
    kind_of(kind)
    registry = registry if registry is not None else default_registry()
    group = f"vrkit.{kind}"
    try:
        loaded = registry.get(kind, name)
    except VrkitError as err:
        raise ConformanceError(f"entry point {name!r} in group {group!r} should load a plugin; found {err}") from None
    if cls is not None and loaded is not cls:
        raise ConformanceError(f"entry point {name!r} in group {group!r} should load {cls.__module__}.{cls.__qualname__}; "
                               f"found {loaded.__module__}.{loaded.__qualname__}")
    if kind_of(loaded) != kind:
        raise ConformanceError(f"entry point {name!r} in group {group!r} should load a {kind} plugin; found a {kind_of(loaded)} one")
    _RUNNERS[kind](loaded)
    return loaded


def _failing(name: str, message: str) -> Check:
    def fails(plugin: Any) -> None:
        raise ConformanceError(message)

    return Check(name, fails)


def _skips_when_unbuildable(check: Check, label: str) -> Check:
    def run(plugin: Any, **options: Any) -> None:
        import pytest

        try:
            check.func(plugin, **options)
        except BuildError:
            pytest.skip(f"{label} cannot be built from its example options: see {label}-check_builds")

    return Check(check.name, run, check.kind, check.options)


def _check_builds(kind: str) -> Check:
    def builds(plugin: Any) -> None:
        from vrkit.testing import bev, dataset, exporter, synthesizer

        if kind == "bev_models":
            bev._make(plugin, bev._grid(plugin, None))
        else:
            {"synthesizers": lambda p: synthesizer._make(p, fit=False), "datasets": dataset._make, "exporters": exporter._make}[kind](plugin)

    return Check("check_builds", builds, kind)


def parametrize_with_checks(
    plugins: Iterable[Any],
    *,
    expected_failed_checks: Mapping[str, str] | Callable[[Any], Mapping[str, str]] | None = None,
):
    """A ``pytest.mark.parametrize("plugin, check", ...)`` over every (plugin, check) pair.

    Ids read ``<PluginClass>-<check_name>`` so ``pytest -k check_gradient_flow`` selects one rule.

    Args:
        plugins: plugin classes (or partials / factories of a known kind).
        expected_failed_checks: ``{check_name: reason}`` (or a function of the plugin returning
            one) for rules a plugin knowingly breaks; those become strict xfails with the reason,
            so they show up in the report and start failing once fixed.

    Needs pytest (imported here, not at module import).
    """
    import pytest

    params = []
    for plugin in plugins:
        label = plugin_label(plugin)
        try:
            kind = kind_of(plugin)
        except ConfigError as err:  # one failing test, not a collection error that takes the other plugins down
            params.append(pytest.param(plugin, _failing("check_interface", str(err)), id=f"{label}-check_interface"))
            continue
        expected = expected_failed_checks(plugin) if callable(expected_failed_checks) else (expected_failed_checks or {})
        # Building is checked once; when it fails, the other checks skip instead of repeating it.
        checks = [_check_builds(kind), *(_skips_when_unbuildable(c, label) for c in _CHECKS[kind])]
        unknown = sorted(set(expected) - {c.name for c in checks})
        if unknown:
            raise ConfigError(f"expected_failed_checks for {label} names unknown checks {unknown}")
        for check in checks:
            marks = [pytest.mark.xfail(reason=expected[check.name], strict=True, raises=ConformanceError)] if check.name in expected else []
            params.append(pytest.param(plugin, check, marks=marks, id=f"{label}-{check.name}"))
    return pytest.mark.parametrize("plugin, check", params)
