"""``vrkit run``: --plan, --only, --out, the executor hook, and exit 2 with one line for every bad recipe."""

from __future__ import annotations

import json
import subprocess
import sys
import types
from pathlib import Path

import pytest

import vrkit.cli.run as run_cli
import vrkit.registry
from vrkit.cli.main import main
from vrkit.registry import Registry
from vrkit.testing.boring import BoringBEVModel, BoringDataset

REPO = Path(__file__).resolve().parents[1]


class RenderableDataset(BoringDataset):
    renders_any_rig = True


RECIPE = """
name: cli
data: {adapter: procedural}
rigs:
  source: {preset: nuscenes_front, resize: [176, 96]}
  targets: [{perturb: {pitch: -4}}, {perturb: {pitch: 4}}]
grid: {x: [0, 50], y: [-25, 25], resolution: 0.5}
model: {name: lss}
experiments: [{kind: source}, {kind: oracle}]
train: {max_steps: 5}
"""


@pytest.fixture(autouse=True)
def registry(monkeypatch):
    """The installed plugins are being written elsewhere: give the CLI a registry of boring ones."""
    reg = Registry([], disabled=())
    reg.register("datasets", "procedural", RenderableDataset)
    reg.register("bev_models", "lss", BoringBEVModel)
    monkeypatch.setattr(vrkit.registry, "default_registry", lambda: reg)
    return reg


@pytest.fixture
def recipe(tmp_path) -> Path:
    path = tmp_path / "cli.yaml"
    path.write_text(RECIPE)
    return path


@pytest.fixture
def no_executor(monkeypatch):
    monkeypatch.setattr(run_cli, "EXECUTOR", "vrkit._no_such_executor_for_tests")


def test_plan_prints_the_table_and_exits_0(recipe, capsys):
    assert main(["run", str(recipe), "--plan"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].split()[:2] == ["STAGE", "KIND"]
    assert "train/oracle/pitch+4" in out and "evaluate/source/pitch-4" in out
    assert out.rstrip().endswith("plan for cli: 15 stages: 6 prepare, 0 fit, 0 transform, 3 train, 5 evaluate, 1 report")


def test_plan_json_only_and_set(recipe, capsys):
    assert main(["run", str(recipe), "--plan", "--json", "--only", "train/*", "--set", "experiments=[{kind: source}]"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [s["id"] for s in data["stages"]] == ["train/source"]
    assert main(["run", str(recipe), "--plan", "--json", "--only", "train/source", "--with-deps"]) == 0
    assert [s["id"] for s in json.loads(capsys.readouterr().out)["stages"]] == ["prepare/source/train", "train/source"]


def test_without_an_executor_it_prints_the_plan_and_says_so(recipe, capsys, no_executor):
    assert main(["run", str(recipe)]) == 2
    captured = capsys.readouterr()
    assert "plan for cli:" in captured.out
    assert captured.err.count("\n") == 1 and "not implemented yet; nothing was run" in captured.err


def test_the_executor_hook_gets_plan_recipe_and_out_dir(recipe, tmp_path, monkeypatch):
    calls = []
    fake = types.ModuleType("vrkit_fake_runner_for_tests")
    fake.execute = lambda plan, rec, out: calls.append((plan, rec, out)) or 0
    monkeypatch.setitem(sys.modules, fake.__name__, fake)
    monkeypatch.setattr(run_cli, "EXECUTOR", fake.__name__)
    out_dir = tmp_path / "my out: dir"
    assert main(["run", str(recipe), "--out", str(out_dir), "--only", "prepare/*"]) == 0
    (plan, rec, out), = calls
    assert out == out_dir and rec.outputs.dir == out_dir
    assert {s.kind for s in plan} == {"prepare"}
    fake.execute = lambda plan, rec, out: 3
    assert main(["run", str(recipe)]) == 3


def test_schema_reference_and_missing_recipe(capsys):
    assert main(["run", "--schema"]) == 0
    out = capsys.readouterr().out
    assert "experiments[].fractions" in out and "trainer:" in out
    assert main(["run"]) == 2
    assert "RECIPE" in capsys.readouterr().err


BAD = [
    # (appended recipe text, --set overrides, expected key path, message fragment)
    ("outputs: {plot: true}", [], "outputs.plot", "did you mean 'plots'?"),
    ("", ["train.max_step=5"], "train.max_step", "did you mean 'max_steps'?"),
    ("train: {lr: 0.1}", [], "train", "given twice in one mapping (lines 10 and 11)"),
    ("", ["train.batch_size=-1"], "train.batch_size", "expected an integer >= 1"),
    ("", ["train.lr=fast"], "train.lr", "expected a number > 0"),
    ("", ["experiments[1]={kind: nvs, synthesizer: h, fractions: [0]}"], "experiments[1].fractions[0]", "(0, 1]"),
    ("", ["model.name=lsd"], "model.name", "did you mean 'lss'?"),
    ("include: missing_base.yaml", [], "include", "cannot read included file"),
    ("", ["experiments[5].kind=source"], "experiments[5]", "out of range"),
    ("", ["train.lr"], "train.lr", "expected KEY=VALUE"),
]


@pytest.mark.parametrize("extra, overrides, key, fragment", BAD, ids=[b[2] for b in BAD])
def test_bad_recipes_exit_2_with_one_line_and_no_traceback(tmp_path, capsys, extra, overrides, key, fragment):
    path = tmp_path / "bad.yaml"
    path.write_text(RECIPE + extra + "\n")
    argv = ["run", str(path), "--plan"]
    for o in overrides:
        argv += ["--set", o]
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err
    assert f": {key}: " in lines[0] and fragment in lines[0], lines[0]
    assert ("bad.yaml" in lines[0]) or ("--set" in lines[0])


def test_only_matching_nothing_exits_2(recipe, capsys):
    assert main(["run", str(recipe), "--plan", "--only", "nothing/*"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no stage matches 'nothing/*'" in err


def test_console_script_path_has_no_traceback(tmp_path):
    """The real process: a schema error is caught before any plugin is imported."""
    path = tmp_path / "typo.yaml"
    path.write_text(RECIPE.replace("grid:", "gird:"))
    proc = subprocess.run([sys.executable, "-m", "vrkit.cli.main", "run", str(path), "--plan"],
                          capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"vrkit: error: {path}: gird: unknown key 'gird'; did you mean 'grid'? "
                                                "expected one of: name, seed, seeds, data, rigs, grid, model, synthesizers, "
                                                "experiments, train, trainer, outputs"]


def test_jobs_must_be_positive(recipe, capsys):
    assert main(["run", str(recipe), "--jobs", "0"]) == 2
    assert capsys.readouterr().err.strip() == "vrkit run: error: --jobs must be at least 1, got 0"
