"""The conformance kit: check any vrkit plugin against its interface's contracts.

vrkit's counterpart of scikit-learn's ``check_estimator``. A plugin author writes::

    from vrkit.testing import parametrize_with_checks

    @parametrize_with_checks([MyModel])
    def test_vrkit_conformance(plugin, check):
        check(plugin)

and gets one test per rule (``test_vrkit_conformance[MyModel-check_output_shape]``, ...); a rule
the plugin knowingly breaks is declared with ``expected_failed_checks={"check_name": "reason"}``.
Without pytest, :func:`check_bev_model`, :func:`check_view_synthesizer` and
:func:`check_dataset_adapter` run every rule and raise :class:`ConformanceError` (an
``AssertionError``) with a message ``"<Kind> X should ...; found ..."`` on the first failure.

A *plugin* here is a class (built with its ``example_options()``) or a factory: a
``functools.partial`` of a class, or any callable (BEV models: ``factory(grid=grid)``;
others: ``factory()``). The rules and their tolerances are documented in
:mod:`vrkit.testing.bev`, :mod:`vrkit.testing.synthesizer` and :mod:`vrkit.testing.dataset`.
Small real plugins to test against live in :mod:`vrkit.testing.boring`.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, Mapping

from vrkit.errors import ConfigError

from vrkit.testing._base import Check, ConformanceError, plugin_class, plugin_label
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
    """The plugin kind (``"bev_models"``, ``"synthesizers"``, ``"datasets"``) of a kind name, class or partial."""
    if isinstance(obj_or_kind, str):
        if obj_or_kind not in _CHECKS:
            raise ConfigError(f"unknown plugin kind {obj_or_kind!r}; expected one of {', '.join(_CHECKS)}", key="kind")
        return obj_or_kind
    from vrkit.interfaces import BEVModel, DatasetAdapter, Exporter, ViewSynthesizer

    cls = plugin_class(obj_or_kind)
    for kind, base in (("bev_models", BEVModel), ("synthesizers", ViewSynthesizer), ("datasets", DatasetAdapter), ("exporters", Exporter)):
        if cls is not None and issubclass(cls, base):
            return kind
    raise ConfigError(
        f"cannot tell the plugin kind of {plugin_label(obj_or_kind)}: pass a BEVModel, ViewSynthesizer or "
        "DatasetAdapter subclass (or a functools.partial of one), or the kind name"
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
        expected = expected_failed_checks(plugin) if callable(expected_failed_checks) else (expected_failed_checks or {})
        checks = checks_for(plugin)
        unknown = sorted(set(expected) - {c.name for c in checks})
        if unknown:
            raise ConfigError(f"expected_failed_checks for {plugin_label(plugin)} names unknown checks {unknown}")
        for check in checks:
            marks = [pytest.mark.xfail(reason=expected[check.name], strict=True, raises=ConformanceError)] if check.name in expected else []
            params.append(pytest.param(plugin, check, marks=marks, id=f"{plugin_label(plugin)}-{check.name}"))
    return pytest.mark.parametrize("plugin, check", params)
