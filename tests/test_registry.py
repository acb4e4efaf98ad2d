"""The plugin registry and `vrkit plugins`: discovery, lazy loading, errors, conflicts, blocking."""

from __future__ import annotations

import argparse
import json
import re
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from vrkit import registry as registry_module
from vrkit.cli import plugins as plugins_cli
from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError, PluginConflictError, PluginLoadError, PluginNotFoundError
from vrkit.registry import KINDS, PluginInfo, Registry
from vrkit.testing.boring import BoringBEVModel, BoringDataset, BoringSynthesizer

GRID = BEVGrid(x=(-8.0, 8.0), y=(-8.0, 8.0), resolution=1.0)


# Tiny tensors: one torch thread per module (see conftest.py).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def ep(name: str, value: str, kind: str = "bev_models") -> EntryPoint:
    return EntryPoint(name, value, KINDS[kind])


def fake_distribution(root: Path, dist: str, version: str, entry_points: dict[str, dict[str, str]]) -> Path:
    """Write a minimal installed distribution (``*.dist-info``) under ``root``; return ``root``."""
    info = root / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    lines = []
    for group, eps in entry_points.items():
        lines.append(f"[{group}]")
        lines += [f"{n} = {v}" for n, v in eps.items()]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture
def lazy_module():
    sys.modules.pop("fixtures.lazy_plugin", None)
    yield "fixtures.lazy_plugin"
    sys.modules.pop("fixtures.lazy_plugin", None)


# -- discovery ------------------------------------------------------------------------------------


def test_entries_read_metadata_only(lazy_module):
    reg = Registry([ep("lazy", f"{lazy_module}:LazyModel"), ep("boring", "vrkit.testing.boring:BoringDataset", "datasets")])
    infos = reg.entries()
    assert [(i.kind, i.name, i.target, i.status) for i in infos] == [
        ("datasets", "boring", "vrkit.testing.boring:BoringDataset", "not loaded"),
        ("bev_models", "lazy", f"{lazy_module}:LazyModel", "not loaded"),
    ]
    assert lazy_module not in sys.modules  # listing imported nothing
    assert reg.names("bev_models") == ["lazy"] and reg.names("synthesizers") == []
    assert [i.name for i in reg.entries("datasets")] == ["boring"]


def test_foreign_groups_are_ignored():
    reg = Registry([EntryPoint("x", "os:path", "pytest11"), ep("b", "vrkit.testing.boring:BoringBEVModel")])
    assert [i.name for i in reg.entries()] == ["b"]


def test_get_imports_lazily_and_caches(lazy_module):
    reg = Registry([ep("lazy", f"{lazy_module}:LazyModel")])
    cls = reg.get("bev_models", "lazy")
    assert cls.__name__ == "LazyModel" and lazy_module in sys.modules
    assert reg.get("bev_models", "lazy") is cls
    assert reg.entries()[0].status == "ok"
    sys.modules.pop(lazy_module)
    assert reg.get("bev_models", "lazy") is cls  # cached: no second import


def test_unknown_kind_is_a_config_error():
    with pytest.raises(ConfigError, match=r"unknown plugin kind 'bev_model'; did you mean 'bev_models'\?"):
        Registry([]).names("bev_model")


def test_unknown_name_lists_known_and_closest():
    reg = Registry([ep("lss", "vrkit.testing.boring:BoringBEVModel"), ep("cvt", "vrkit.testing.boring:BoringBEVModel")])
    with pytest.raises(PluginNotFoundError) as info:
        reg.get("bev_models", "lsss")
    msg = str(info.value)
    assert msg == "no bev_models plugin named 'lsss'; did you mean 'lss'? known bev_models: cvt, lss"
    with pytest.raises(PluginNotFoundError) as info:  # nothing close: still two clauses, not two sentences run together
        reg.get("bev_models", "nosuch")
    assert str(info.value) == "no bev_models plugin named 'nosuch'; known bev_models: cvt, lss"


def test_unknown_name_mentions_other_kind():
    reg = Registry([ep("boring", "vrkit.testing.boring:BoringDataset", "datasets")])
    with pytest.raises(PluginNotFoundError, match=r"'boring' is a plugin of kind datasets"):
        reg.get("bev_models", "boring")


# -- load failures --------------------------------------------------------------------------------


def test_import_failure_is_reported_and_isolated():
    reg = Registry([ep("broken", "fixtures.broken_plugin:Model"), ep("fine", "vrkit.testing.boring:BoringBEVModel")])
    with pytest.raises(PluginLoadError) as info:
        reg.get("bev_models", "broken")
    msg = str(info.value)
    assert msg.startswith("bev_models plugin 'broken' (fixtures.broken_plugin:Model from <unknown>) failed to load")
    assert "ModuleNotFoundError: No module named 'vrkit_no_such_dependency'" in msg
    assert isinstance(info.value.__cause__, ModuleNotFoundError)
    assert reg.get("bev_models", "fine") is BoringBEVModel  # the others still work
    status = {i.name: i.status for i in reg.entries()}
    assert status == {"broken": "error: ModuleNotFoundError: No module named 'vrkit_no_such_dependency'", "fine": "ok"}
    with pytest.raises(PluginLoadError, match="failed to load"):  # the failure is remembered
        reg.get("bev_models", "broken")


def test_load_error_names_distribution_and_version(tmp_path):
    root = fake_distribution(tmp_path, "acme-broken", "0.3", {"vrkit.bev_models": {"b": "acme_missing.mod:Model"}})
    reg = Registry.from_paths([root], disabled=())
    with pytest.raises(PluginLoadError, match=r"\(acme_missing.mod:Model from acme-broken==0.3\) failed to load: ModuleNotFoundError"):
        reg.get("bev_models", "b")


@pytest.mark.parametrize(
    "target, reason",
    [
        ("fixtures.lazy_plugin:make_model", r"is a function, expected a subclass of vrkit.interfaces.BEVModel"),
        ("fixtures.lazy_plugin:NOT_A_CLASS", r"42 is a int, expected a subclass"),
        ("vrkit.testing.boring:BoringDataset", r"BoringDataset is not a subclass of vrkit.interfaces.BEVModel"),
        ("vrkit.interfaces:BEVModel", r"BEVModel does not implement the abstract method\(s\) forward"),
        ("fixtures.lazy_plugin:Missing", r"AttributeError: module 'fixtures.lazy_plugin' has no attribute 'Missing'"),
    ],
)
def test_wrong_objects_are_refused(target, reason):
    reg = Registry([ep("x", target)])
    with pytest.raises(PluginLoadError, match=reason):
        reg.get("bev_models", "x")


# -- create ---------------------------------------------------------------------------------------


def test_create_builds_an_instance():
    reg = Registry([ep("lazy", "fixtures.lazy_plugin:NeedsTwo")])
    model = reg.create("bev_models", "lazy", grid=GRID, width=3)
    assert (model.width, model.depth) == (3, 1.0)


def test_create_unknown_option_suggests_and_lists():
    reg = Registry([ep("two", "fixtures.lazy_plugin:NeedsTwo")])
    with pytest.raises(ConfigError) as info:
        reg.create("bev_models", "two", grid=GRID, width=3, dept=2.0)
    assert str(info.value) == (
        "dept: bev_models plugin 'two': unknown option 'dept'; did you mean 'depth'? "
        "accepted parameters: grid, width, depth=1.0"
    )


def test_options_the_caller_supplies_are_not_listed_as_accepted():
    from vrkit.registry import check_options
    from fixtures.lazy_plugin import NeedsTwo

    with pytest.raises(ConfigError) as info:  # a recipe may not set a BEV model's grid: do not offer it
        check_options(NeedsTwo, {"grid": None, "width": 3, "gird": 1}, plugin="bev_models plugin 'two'", supplied=("grid",))
    assert str(info.value) == "gird: bev_models plugin 'two': unknown option 'gird'; accepted parameters: width, depth=1.0"


def test_create_missing_option():
    reg = Registry([ep("two", "fixtures.lazy_plugin:NeedsTwo")])
    with pytest.raises(ConfigError, match=r"missing required option\(s\) width; accepted parameters: grid, width, depth=1.0"):
        reg.create("bev_models", "two", grid=GRID)


def test_create_does_not_hide_plugin_bugs():
    reg = Registry([ep("buggy", "fixtures.lazy_plugin:BuggyInit")])
    with pytest.raises(TypeError, match="has no len"):
        reg.create("bev_models", "buggy", grid=GRID)


# -- register -------------------------------------------------------------------------------------


def test_register_in_process_and_duplicates():
    reg = Registry([ep("lss", "vrkit.testing.boring:BoringBEVModel")])
    reg.register("synthesizers", "boring", BoringSynthesizer)
    assert reg.get("synthesizers", "boring") is BoringSynthesizer
    info = reg.info("synthesizers", "boring")
    assert info == PluginInfo("synthesizers", "boring", "vrkit.testing.boring:BoringSynthesizer", "<in-process>", "", "ok")
    with pytest.raises(PluginConflictError, match=r"cannot register synthesizers plugin 'boring' from <in-process>: already registered by <in-process>"):
        reg.register("synthesizers", "boring", BoringSynthesizer)
    with pytest.raises(PluginConflictError, match=r"already registered by <unknown> \(vrkit.testing.boring:BoringBEVModel\)"):
        reg.register("bev_models", "lss", BoringBEVModel, distribution="notebook")


def test_register_validates_before_recording():
    reg = Registry([])
    with pytest.raises(PluginLoadError, match="BoringDataset is not a subclass of vrkit.interfaces.ViewSynthesizer"):
        reg.register("synthesizers", "wrong", BoringDataset)
    assert reg.names("synthesizers") == []


# -- conflicts and duplicates ---------------------------------------------------------------------


def test_two_distributions_conflict_at_use(tmp_path):
    a = fake_distribution(tmp_path / "a", "acme-a", "1.0", {"vrkit.bev_models": {"net": "vrkit.testing.boring:BoringBEVModel"}})
    b = fake_distribution(tmp_path / "b", "acme-b", "2.0", {"vrkit.bev_models": {"net": "fixtures.lazy_plugin:LazyModel"}})
    reg = Registry.from_paths([a, b], disabled=())
    assert reg.names("bev_models") == ["net"]
    statuses = {i.distribution: i.status for i in reg.entries()}
    assert statuses == {
        "acme-a": "error: name conflict: also registered by acme-b==2.0",
        "acme-b": "error: name conflict: also registered by acme-a==1.0",
    }
    with pytest.raises(PluginConflictError) as info:
        reg.get("bev_models", "net")
    msg = str(info.value)
    assert "acme-a==1.0 (vrkit.testing.boring:BoringBEVModel)" in msg and "acme-b==2.0 (fixtures.lazy_plugin:LazyModel)" in msg
    # Either provider can be named explicitly (PEP 503 spelling differences are fine).
    assert reg.get("bev_models", "acme_a:net") is BoringBEVModel
    assert reg.get("bev_models", "acme-b:net").__name__ == "LazyModel"
    with pytest.raises(PluginNotFoundError, match="not provided by distribution 'acme-c'; it is provided by acme-a, acme-b"):
        reg.get("bev_models", "acme-c:net")


def test_same_distribution_twice_is_deduplicated(tmp_path):
    a = fake_distribution(tmp_path / "a", "acme-a", "1.0", {"vrkit.bev_models": {"net": "vrkit.testing.boring:BoringBEVModel"}})
    reg = Registry.from_paths([a, a], disabled=())
    assert [(i.name, i.distribution, i.version) for i in reg.entries()] == [("net", "acme-a", "1.0")]
    assert reg.get("bev_models", "net") is BoringBEVModel


def test_unknown_distribution_same_name_different_targets_conflict():
    reg = Registry([ep("x", "vrkit.testing.boring:BoringBEVModel"), ep("x", "fixtures.lazy_plugin:LazyModel")])
    with pytest.raises(PluginConflictError):
        reg.get("bev_models", "x")
    same = Registry([ep("x", "vrkit.testing.boring:BoringBEVModel")] * 2)
    assert len(same.entries()) == 1


# -- blocking -------------------------------------------------------------------------------------


def test_disable_env_blocks_by_name_and_kind(monkeypatch):
    eps = [
        ep("a", "vrkit.testing.boring:BoringBEVModel"),
        ep("b", "vrkit.testing.boring:BoringBEVModel"),
        ep("b", "vrkit.testing.boring:BoringDataset", "datasets"),
    ]
    monkeypatch.setenv("VRKIT_DISABLE_PLUGINS", "a, datasets:b")
    reg = Registry(eps)
    assert reg.names("bev_models") == ["b"] and reg.names("datasets") == []
    assert {(i.kind, i.name): i.status for i in reg.entries()} == {
        ("bev_models", "a"): "disabled",
        ("bev_models", "b"): "not loaded",
        ("datasets", "b"): "disabled",
    }
    with pytest.raises(PluginNotFoundError, match=r"bev_models plugin 'a' is disabled by \$VRKIT_DISABLE_PLUGINS"):
        reg.get("bev_models", "a")
    assert reg.get("bev_models", "b") is BoringBEVModel
    monkeypatch.delenv("VRKIT_DISABLE_PLUGINS")
    assert Registry(eps).names("bev_models") == ["a", "b"]


# -- module-level conveniences ---------------------------------------------------------------------


def test_default_registry_is_cached_and_reads_installed_metadata():
    registry_module.default_registry.cache_clear()
    try:
        reg = registry_module.default_registry()
        assert registry_module.default_registry() is reg
        assert registry_module.plugin_names("bev_models") == reg.names("bev_models")
        # The installed distribution's entry points are listed (metadata only, nothing imported).
        assert {i.distribution for i in reg.entries()} >= {"vrkit"}
    finally:
        registry_module.default_registry.cache_clear()


def test_convenience_functions_use_the_default_registry(monkeypatch):
    reg = Registry([ep("boring", "vrkit.testing.boring:BoringBEVModel")])
    monkeypatch.setattr(registry_module, "default_registry", lambda: reg)
    assert registry_module.get_plugin("bev_models", "boring") is BoringBEVModel
    assert registry_module.plugin_names("bev_models") == ["boring"]
    model = registry_module.create_plugin("bev_models", "boring", grid=GRID, channels=4)
    assert isinstance(model, BoringBEVModel) and model.channels == 4


# -- vrkit plugins --------------------------------------------------------------------------------


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    plugins_cli.add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["plugins", *argv])


def _cli_registry(tmp_path) -> Registry:
    good = fake_distribution(tmp_path / "good", "acme-good", "1.0", {
        "vrkit.bev_models": {"boring": "vrkit.testing.boring:BoringBEVModel"},
        "vrkit.synthesizers": {"warp": "vrkit.testing.boring:BoringSynthesizer"},
        "vrkit.datasets": {"boring": "vrkit.testing.boring:BoringDataset"},
    })
    bad = fake_distribution(tmp_path / "bad", "acme-bad", "0.1", {"vrkit.bev_models": {"broken": "fixtures.broken_plugin:Model"}})
    return Registry.from_paths([good, bad], disabled=())


def test_cli_table_lists_without_importing(tmp_path, capsys):
    assert plugins_cli.run(_args(), registry=_cli_registry(tmp_path)) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["KIND", "NAME", "TARGET", "DISTRIBUTION", "STATUS"]
    assert lines[1].split() == ["datasets", "boring", "vrkit.testing.boring:BoringDataset", "acme-good==1.0", "not", "loaded"]
    assert [line.split()[1] for line in lines[1:]] == ["boring", "warp", "boring", "broken"]


def test_cli_json_and_kind_filter(tmp_path, capsys):
    assert plugins_cli.run(_args("--json", "--kind", "bev_models"), registry=_cli_registry(tmp_path)) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows == [
        {"kind": "bev_models", "name": "boring", "target": "vrkit.testing.boring:BoringBEVModel",
         "distribution": "acme-good", "version": "1.0", "status": "not loaded"},
        {"kind": "bev_models", "name": "broken", "target": "fixtures.broken_plugin:Model",
         "distribution": "acme-bad", "version": "0.1", "status": "not loaded"},
    ]


def test_cli_check_reports_pass_and_fail(tmp_path, capsys):
    assert plugins_cli.run(_args("--check", "--json"), registry=_cli_registry(tmp_path)) == 1
    rows = {(r["kind"], r["name"]): r for r in json.loads(capsys.readouterr().out)}
    for key in [("bev_models", "boring"), ("synthesizers", "warp"), ("datasets", "boring")]:
        assert (rows[key]["check"], rows[key]["status"]) == ("pass", "ok")
    broken = rows[("bev_models", "broken")]
    assert broken["check"] == "fail"
    assert broken["status"] == "error: ModuleNotFoundError: No module named 'vrkit_no_such_dependency'"
    assert "failed to load" in broken["message"]


def test_cli_check_all_good_exits_zero_and_shows_table(tmp_path, capsys):
    good = Registry([ep("boring", "vrkit.testing.boring:BoringBEVModel")])
    assert plugins_cli.run(_args("--check"), registry=good) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[-1] == "CHECK" and out[1].split()[-1] == "pass" and out[-1] == "1 plugin(s), 0 failed"


def test_cli_check_shows_conformance_failure(capsys):
    reg = Registry([])
    reg.register("bev_models", "lazy", __import__("fixtures.lazy_plugin", fromlist=["NeedsTwo"]).NeedsTwo)
    assert plugins_cli.run(_args("--check"), registry=reg) == 1
    row = capsys.readouterr().out.splitlines()[1]
    assert "fail: BEV model NeedsTwo should build from its example options (example_options() passed to the constructor); found TypeError" in row


def test_cli_shows_conflicts_instead_of_crashing(tmp_path, capsys):
    a = fake_distribution(tmp_path / "a", "acme-a", "1.0", {"vrkit.bev_models": {"net": "vrkit.testing.boring:BoringBEVModel"}})
    b = fake_distribution(tmp_path / "b", "acme-b", "2.0", {"vrkit.bev_models": {"net": "vrkit.testing.boring:BoringBEVModel"}})
    reg = Registry.from_paths([a, b], disabled=())
    assert plugins_cli.run(_args(), registry=reg) == 0
    out = capsys.readouterr().out
    assert "error: name conflict: also registered by acme-b==2.0" in out
    assert plugins_cli.run(_args("--check", "--json"), registry=reg) == 1
    rows = json.loads(capsys.readouterr().out)
    assert [r["check"] for r in rows] == ["fail", "fail"]


def test_cli_through_main_entry_point(monkeypatch, capsys):
    from vrkit.cli.main import main

    reg = Registry([ep("boring", "vrkit.testing.boring:BoringBEVModel")])
    monkeypatch.setattr(plugins_cli, "default_registry", lambda: reg)
    assert main(["plugins", "--json"]) == 0
    assert [r["name"] for r in json.loads(capsys.readouterr().out)] == ["boring"]


def test_listing_imports_no_plugin_code():
    import subprocess

    code = (
        "import io, json, sys, contextlib\n"
        "from vrkit.cli.plugins import main\n"
        "out = io.StringIO()\n"
        "with contextlib.redirect_stdout(out):\n"
        "    assert main(['--json']) == 0\n"
        "modules = {r['target'].split(':')[0] for r in json.loads(out.getvalue())}\n"
        "print(json.dumps(sorted(m for m in modules if m in sys.modules)))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == []


def test_register_refuses_reserved_names():
    with pytest.raises(ConfigError, match=r"contain no ':'"):
        Registry([]).register("bev_models", "a:b", BoringBEVModel)


def test_distribution_without_a_name_does_not_break_discovery(tmp_path):
    info = tmp_path / "nameless-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\n")
    (info / "entry_points.txt").write_text("[vrkit.bev_models]\nx = vrkit.testing.boring:BoringBEVModel\n")
    reg = Registry.from_paths([tmp_path], disabled=())
    assert [(i.name, i.distribution) for i in reg.entries()] == [("x", "<unknown>")]
    assert reg.get("bev_models", "x") is BoringBEVModel


@pytest.mark.parametrize("args", [["plugins"], ["plugins", "--json"]])
def test_listing_plugins_imports_no_torch(args):
    # Listing reads entry-point metadata only; importing torch alone takes seconds (issue 15).
    import subprocess

    code = ("import sys; from vrkit.cli.main import main; rc = main(%r); "
            "sys.exit(rc or (3 if 'torch' in sys.modules else 0))" % (args,))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr or "vrkit plugins imported torch"
    assert "lss" in done.stdout


class Typed:
    def __init__(self, frames_per_scene: int = 8, rate: float = 1.0, name: str | None = None, flag: bool = False, rig=None):
        pass


class SelfChecking(Typed):
    @classmethod
    def validate_options(cls, options):
        if options.get("rate", 1.0) > 10:
            raise ConfigError(f"rate must be at most 10, got {options['rate']}", key="rate")


@pytest.mark.parametrize("options, message", [
    ({"frames_per_scene": "abc"}, "option 'frames_per_scene' must be int (the constructor says int); got 'abc'"),
    ({"frames_per_scene": 2.5}, "option 'frames_per_scene' must be int"),
    ({"flag": 1}, "option 'flag' must be bool"),
    ({"name": 3}, "option 'name' must be str (the constructor says str | None); got 3"),
])
def test_option_types_are_checked_from_the_signature(options, message):
    with pytest.raises(ConfigError, match=re.escape(message)) as info:
        registry_module.check_options(Typed, options, plugin="datasets plugin 'typed'")
    assert info.value.key == next(iter(options))


def test_options_that_fit_the_signature_pass_and_plugins_may_check_their_own():
    registry_module.check_options(Typed, {"frames_per_scene": 4, "rate": 2, "name": None, "flag": True, "rig": {"preset": "x"}})
    registry_module.check_options(Typed, {"rate": "1e-3"})  # YAML reads 1e-3 as text
    with pytest.raises(ConfigError, match="datasets plugin 'checked': rate must be at most 10, got 20") as info:
        registry_module.check_options(SelfChecking, {"rate": 20}, plugin="datasets plugin 'checked'")
    assert info.value.key == "rate"


def test_check_one_plugin_by_name_or_kind_and_name(capsys):
    reg = Registry([])
    reg.register("bev_models", "boring", BoringBEVModel)
    reg.register("synthesizers", "boring", BoringSynthesizer)
    reg.register("datasets", "plain", BoringDataset)
    args = argparse.Namespace(check="synthesizers:boring", json=True, kind=None)
    assert plugins_cli.run(args, registry=reg) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["kind"], r["name"], r["check"]) for r in rows] == [("synthesizers", "boring", "pass")]
    args = argparse.Namespace(check="plain", json=True, kind=None)
    assert plugins_cli.run(args, registry=reg) == 0
    assert [r["name"] for r in json.loads(capsys.readouterr().out)] == ["plain"]
    with pytest.raises(ConfigError, match="no installed plugin 'nope'; expected NAME or KIND:NAME, one of bev_models:boring"):
        plugins_cli.run(argparse.Namespace(check="nope", json=False, kind=None), registry=reg)
    with pytest.raises(ConfigError, match=r"^--check: no installed plugin 'borin'; did you mean 'boring'\? expected NAME or KIND:NAME"):
        plugins_cli.run(argparse.Namespace(check="borin", json=False, kind=None), registry=reg)


def test_disabling_one_distributions_provider_keeps_the_other(tmp_path):
    a = fake_distribution(tmp_path / "a", "acme-a", "1.0", {"vrkit.bev_models": {"net": "vrkit.testing.boring:BoringBEVModel"}})
    b = fake_distribution(tmp_path / "b", "acme-b", "2.0", {"vrkit.bev_models": {"net": "fixtures.lazy_plugin:LazyModel"}})
    reg = Registry.from_paths([a, b], disabled=["acme_b:net"])
    assert reg.names("bev_models") == ["net"]
    assert {i.distribution: i.status for i in reg.entries()} == {"acme-a": "not loaded", "acme-b": "disabled"}
    assert reg.get("bev_models", "net") is BoringBEVModel
    both = Registry.from_paths([a, b], disabled=["acme-a:net", "acme-b:net"])
    with pytest.raises(PluginNotFoundError, match="is disabled"):
        both.get("bev_models", "net")
    # the conflict error's hint is one that works
    with pytest.raises(PluginConflictError, match=r"block one with \$VRKIT_DISABLE_PLUGINS=acme-a:net"):
        Registry.from_paths([a, b], disabled=()).get("bev_models", "net")


def test_a_third_party_lss_leaves_the_shipped_recipes_working(tmp_path, capsys):
    """First-party names stay first-party: the plain name is vrkit's, with one warning line."""
    from importlib import metadata

    from vrkit.recipes import build_plan, load_recipe

    other = fake_distribution(tmp_path / "acme", "acme-vr", "0.3", {"vrkit.bev_models": {"lss": "fixtures.lazy_plugin:LazyModel"}})
    shipped = [ep for ep in metadata.distribution("vrkit").entry_points if ep.group.startswith("vrkit.")]
    reg = Registry([*shipped, *metadata.distributions(path=[str(other)]).__iter__().__next__().entry_points], disabled=())
    statuses = {(i.name, i.distribution): i.status for i in reg.entries("bev_models")}
    assert statuses[("lss", "acme-vr")] == "shadowed by vrkit==0.2.0: name it acme-vr:lss"
    recipe = load_recipe(Path(__file__).resolve().parents[1] / "recipes" / "pitch_sweep.yaml", registry=reg)
    assert recipe.model.distribution == "vrkit" and recipe.model.cls.__module__.startswith("vrkit_lss")
    assert len(build_plan(recipe)) > 0
    reg.get("bev_models", "lss")
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["vrkit: warning: bev_models plugin 'lss' is vrkit's own; acme-vr==0.3 also registers it, reached as "
                   "'acme-vr:lss'"]
    assert reg.get("bev_models", "acme-vr:lss").__name__ == "LazyModel"


@pytest.mark.parametrize("all_warnings", [True, False])  # plugins --check, and the runner's trainings
def test_lightnings_banners_and_harmless_warnings_are_kept_quiet(capfd, all_warnings):
    import logging
    import warnings

    import lightning as L

    from vrkit.training.quiet import quiet_lightning

    level = logging.getLogger("lightning.pytorch").level
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with quiet_lightning(all_warnings=all_warnings):
            L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False, enable_progress_bar=False)
            warnings.warn("You defined a `validation_step` but have no `val_dataloader`. Skipping val loop.")
            warnings.warn("a warning about the user's data")
    out, err = capfd.readouterr()
    assert "GPU available" not in out + err and "Tip" not in out + err
    assert [str(w.message) for w in caught] == ([] if all_warnings else ["a warning about the user's data"])
    assert logging.getLogger("lightning.pytorch").level == level  # restored
