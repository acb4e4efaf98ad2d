"""``vrkit report --results``: evaluations run elsewhere count in a report, matched by stage key."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from test_runner import RECIPE, load, make_registry
from vrkit.errors import ConfigError
from vrkit.report import write_report
from vrkit.runner import execute

SMALL = ["experiments=[{kind: source}, {kind: nvs, synthesizer: boring, fractions: [0.5]}, {kind: oracle}]",
         "rigs.sweeps=[{pitch: [4]}]"]


@pytest.fixture(scope="module")
def two_machines(tmp_path_factory) -> tuple[Path, Path, Path]:
    """Seed 0 run in one folder, seed 1 in another (two machines that share no storage), and the
    recipe file; each folder holds only its own seed's stages."""
    tmp = tmp_path_factory.mktemp("machines")
    recipe_file = tmp / "r.yaml"
    recipe_file.write_text(RECIPE)
    folders = []
    for seed in (0, 1):
        recipe, plan = load(recipe_file, [*SMALL, f"seeds=[{seed}]"])
        execute(plan, recipe, tmp / f"seed{seed}", quiet=True)
        folders.append(tmp / f"seed{seed}")
    return recipe_file, folders[0], folders[1]


def _report(machines, out, results=(), overrides=()):
    """The two-seed report written into ``out``, reading seed 1's machine's stage store."""
    recipe_file, _, seed1 = machines
    recipe, plan = load(recipe_file, [*SMALL, "seeds=[0,1]", f"outputs.stages={seed1 / 'stages'}", *overrides])
    return write_report(plan, recipe, out, results=results)


def _seed_rows(folder: Path) -> dict[str, float]:
    rows = json.loads((folder / "results.json").read_text())["results"]
    return {r["key"]: r["iou"] for r in rows if r["row"] == "seed"}


def test_two_runs_of_one_seed_each_make_the_two_seed_report(two_machines, tmp_path, capsys):
    _, seed0, seed1 = two_machines
    assert {r["seed"] for r in json.loads((seed1 / "results.json").read_text())["results"]} == {1}
    capsys.readouterr()
    note = _report(two_machines, tmp_path / "both", [seed0 / "results.json"])
    merged = json.loads((tmp_path / "both" / "results.json").read_text())
    # every evaluation of the two-seed plan: seed 1's from the store, seed 0's from the file, same IoUs
    assert not merged["missing"]
    assert _seed_rows(tmp_path / "both") == {**_seed_rows(seed1), **_seed_rows(seed0)}
    assert len(_seed_rows(tmp_path / "both")) == 2 * len(_seed_rows(seed0))
    assert merged["imported"] == {str(seed0 / "results.json"): len(_seed_rows(seed0))}
    # the summaries are over both seeds
    cells = [r for r in merged["summary"] if r["method"] == "source"]
    assert cells and all(r["n"] == 2 for r in cells)
    assert f"results over 2 seeds ({len(_seed_rows(seed0))} read from 1 results file(s)); report in" in note
    assert "With 2 seeds a difference needs to be large" in (tmp_path / "both" / "report.md").read_text()
    assert "read back from results files" in (tmp_path / "both" / "report.md").read_text()
    assert " Mean over 2 seeds (0, 1) ± " in (tmp_path / "both" / "report.md").read_text()
    assert capsys.readouterr().err == ""
    # without the file the same report lists seed 0 as not run yet, and does not claim two seeds per cell
    _report(two_machines, tmp_path / "one")
    assert len(json.loads((tmp_path / "one" / "results.json").read_text())["missing"]) == len(_seed_rows(seed0))
    for name in ("report.md", "report.html"):
        text = (tmp_path / "one" / name).read_text()
        assert "Mean over 2 seeds" not in text and "Mean over the seeds each cell has of 2 (0, 1;" in text


def test_results_of_other_settings_are_refused_and_nothing_is_written(two_machines, tmp_path):
    _, seed0, _ = two_machines
    out = tmp_path / "report"
    with pytest.raises(ConfigError) as info:
        _report(two_machines, out, [seed0 / "results.json"], ["train.lr=0.002"])
    assert str(info.value) == (f"{seed0 / 'results.json'}: none of its {len(_seed_rows(seed0))} results is an evaluation of "
                               "this recipe (their stage keys differ: another recipe, other settings, or another vrkit version)")
    assert not out.exists()


def test_a_file_of_other_seeds_only_is_refused_saying_which_seeds(two_machines, tmp_path):
    recipe_file, seed0, seed1 = two_machines
    recipe, plan = load(recipe_file, [*SMALL, "seeds=[1]", f"outputs.stages={seed1 / 'stages'}"])
    with pytest.raises(ConfigError) as info:
        write_report(plan, recipe, tmp_path / "report", results=[seed0 / "results.json"])
    assert str(info.value) == (f"{seed0 / 'results.json'}: its {len(_seed_rows(seed0))} results are all of seed(s) 0, "
                               "which this recipe does not run (seeds: 1), so none can be reused; to run seed(s) 1 beside "
                               "them: --set 'seeds=[0, 1]'")
    assert not (tmp_path / "report").exists()


def _edited(seed0: Path, tmp_path: Path, edit) -> Path:
    data = json.loads((seed0 / "results.json").read_text())
    edit(data["results"])
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda rows: rows[0].update(rig="pitch+9"), "results[0].rig: 'pitch+9', but the row's stage key is the evaluation"),
    (lambda rows: rows[0].update(seed=7), "results[0].seed: 7, but the row's stage key is the evaluation"),
    (lambda rows: rows[0].update(iou=1.5), "results[0].iou: 1.5; expected an IoU between 0 and 1"),
    (lambda rows: rows[0].update(iou=None), "results[0].iou: None; expected an IoU between 0 and 1"),
    (lambda rows: rows[0].update(frames="six"), "results[0].frames: 'six'; expected a frame count"),
    (lambda rows: rows[0].pop("key"), "results[0]: no stage key ('key')"),
])
def test_an_edited_row_is_refused_in_one_line(two_machines, tmp_path, edit, message):
    _, seed0, _ = two_machines
    path = _edited(seed0, tmp_path, edit)
    with pytest.raises(ConfigError) as info:
        _report(two_machines, tmp_path / "report", [path])
    assert str(info.value).startswith(f"{path}: {message}") and "\n" not in str(info.value)
    assert not (tmp_path / "report").exists()


def test_two_files_that_disagree_on_one_evaluation_are_refused(two_machines, tmp_path):
    _, seed0, _ = two_machines
    path = _edited(seed0, tmp_path, lambda rows: rows[0].update(iou=rows[0]["iou"] / 2 + 0.01))
    with pytest.raises(ConfigError, match=r"edited.json: results\[0\].iou: IoU .* but .*results.json has .* for the same evaluation"):
        _report(two_machines, tmp_path / "report", [seed0 / "results.json", path])


def test_the_stores_own_result_wins_and_a_disagreeing_file_is_reported(two_machines, tmp_path, capsys):
    _, seed0, seed1 = two_machines
    first = json.loads((seed1 / "results.json").read_text())["results"][0]
    assert first["seed"] == 1
    path = _edited(seed1, tmp_path, lambda rows: rows[0].update(iou=rows[0]["iou"] / 2 + 0.01))
    capsys.readouterr()
    _report(two_machines, tmp_path / "report", [path, seed0 / "results.json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"vrkit: warning: {path}: ") and "the report uses the stage store's" in err[0]
    assert _seed_rows(tmp_path / "report")[first["key"]] == first["iou"]


def test_rows_of_seeds_the_recipe_does_not_run_are_left_out_with_a_warning(two_machines, tmp_path, capsys):
    recipe_file, seed0, _ = two_machines
    _report(two_machines, tmp_path / "merged", [seed0 / "results.json"])
    both = tmp_path / "merged" / "results.json"  # seeds 0 and 1
    recipe, plan = load(recipe_file, [*SMALL, "seeds=[0]"])
    capsys.readouterr()
    write_report(plan, recipe, tmp_path / "only0", results=[both])
    n = len(_seed_rows(seed0))
    assert capsys.readouterr().err.strip() == (f"vrkit: warning: {both}: {n} of its {2 * n} results are not evaluations of this "
                                               "recipe (other seeds, settings or vrkit version); left out")
    assert _seed_rows(tmp_path / "only0") == _seed_rows(seed0)


def test_vrkit_report_command(two_machines, tmp_path, monkeypatch, capsys):
    import vrkit.registry
    from vrkit.cli.main import main

    recipe_file, seed0, seed1 = two_machines
    monkeypatch.setattr(vrkit.registry, "default_registry", make_registry)
    sets = [a for o in [*SMALL, "seeds=[0,1]", f"outputs.stages={seed1 / 'stages'}"] for a in ("--set", o)]
    capsys.readouterr()
    assert main(["report", str(recipe_file), "--out", str(tmp_path / "r"), *sets, "--results", str(seed0 / "results.json")]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("vrkit report: ") and "over 2 seeds" in out and "not run yet" not in out
    # a file that is not there: one line, exit 2, nothing written
    assert main(["report", str(recipe_file), "--out", str(tmp_path / "new"), *sets, "--results", str(tmp_path / "no.json")]) == 2
    assert capsys.readouterr().err.strip() == f"vrkit: error: {tmp_path / 'no.json'}: no such file"
    assert not (tmp_path / "new").exists()
    (tmp_path / "odd.json").write_text("[1, 2]")
    assert main(["report", str(recipe_file), "--out", str(tmp_path / "new"), *sets, "--results", str(tmp_path / "odd.json")]) == 2
    assert "is not a vrkit results.json" in capsys.readouterr().err


def test_a_results_file_without_per_seed_rows_and_a_foreign_folder_are_refused(two_machines, tmp_path, monkeypatch, capsys):
    import vrkit.registry
    from vrkit.cli.main import main

    recipe_file, seed0, seed1 = two_machines
    summaries = _edited(seed0, tmp_path, lambda rows: [r.update(row="summary") for r in rows])
    with pytest.raises(ConfigError, match=r"edited.json: holds no per-seed results \(rows with row: seed\) among its \d+ rows$"):
        _report(two_machines, tmp_path / "report", [summaries])
    monkeypatch.setattr(vrkit.registry, "default_registry", make_registry)
    sets = [a for o in [*SMALL, f"outputs.stages={seed1 / 'stages'}"] for a in ("--set", o)]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["report", str(recipe_file), "--out", str(tmp_path / "mine"), *sets]) == 2
    assert "holds files vrkit did not write ('notes.txt')" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["notes.txt"]


def _stage_keys(store: Path) -> set[str]:
    """Keys of the finished stages in ``store`` (folders ``<kind>/<slug>-<key>``)."""
    return {p.name.rsplit("-", 1)[1] for p in store.glob("*/*") if (p / "done.json").is_file()}


def test_vrkit_run_results_computes_only_what_the_file_lacks(two_machines, tmp_path, monkeypatch, capsys):
    """A run folder lost with a session: what its results.json holds is not computed again."""
    import vrkit.registry
    from vrkit.cli.main import main

    recipe_file, seed0, _ = two_machines
    monkeypatch.setattr(vrkit.registry, "default_registry", make_registry)
    recipe, plan = load(recipe_file, [*SMALL, "seeds=[0]"])
    oracle = plan["evaluate/oracle/pitch+4"]
    lacking = _edited(seed0, tmp_path, lambda rows: rows.remove(next(r for r in rows if r["key"] == oracle.key)))
    sets = [a for o in [*SMALL, "seeds=[0]"] for a in ("--set", o)]
    capsys.readouterr()
    out = tmp_path / "again"
    assert main(["run", str(recipe_file), "--out", str(out), *sets, "--results", str(lacking)]) == 0
    # the oracle's evaluation and what it needs, nothing else
    chain = plan.select(oracle.id, with_deps=True)
    assert _stage_keys(out / "stages") == {s.key for s in chain}
    n = len(plan.of_kind("evaluate"))
    assert f"vrkit run: {n - 1} evaluation(s) taken from {lacking}; {len(plan) - len(chain) - 1} stage(s) not run for them" \
        in capsys.readouterr().err
    # the same IoU as the first run's, and the report has every evaluation of the plan
    assert _seed_rows(out) == _seed_rows(seed0)
    assert not json.loads((out / "results.json").read_text())["missing"]
    # --plan shows the smaller plan; a file of another recipe is refused in one line, nothing written
    assert main(["run", str(recipe_file), *sets, "--plan", "--results", str(seed0 / "results.json")]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "plan for r: 1 stage: 0 prepare, 0 fit, 0 transform, 0 train, 0 evaluate, 1 report"
    assert main(["run", str(recipe_file), "--out", str(tmp_path / "new"), *sets, "--set", "train.lr=0.002",
                 "--results", str(seed0 / "results.json")]) == 2
    assert "none of its" in capsys.readouterr().err and not (tmp_path / "new").exists()
