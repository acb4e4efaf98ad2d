"""The stage executor: every experiment kind runs, outputs are reused, resumed, atomic; clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from vrkit.errors import ConfigError, DataError, UnsupportedRigError
from vrkit.recipes import build_plan, load_recipe
from vrkit.registry import Registry
from vrkit.runner import OutputError, execute, stage_folders
from vrkit.runner import stages as stage_mod
from vrkit.runner.stages import MODEL_FILE, transform_choice
from vrkit.store import DONE, StageStore
from vrkit.testing.boring import BoringBEVModel, BoringDataset, BoringSynthesizer


class RenderableBoring(BoringDataset):
    """Boring frames for any rig (splits train and val), optionally with fewer training frames."""

    renders_any_rig = True

    def __init__(self, num_frames: int = 6, train_frames: int | None = None):
        super().__init__(num_frames=num_frames)
        self.train_frames = train_frames

    def frames(self, split, rig=None):
        frames = super().frames(split, rig)
        if split == "train" and self.train_frames is not None:
            return [frames[i] for i in range(self.train_frames)]
        return frames


class RecordedBoring(RenderableBoring):
    renders_any_rig = False


class FittedSynthesizer(BoringSynthesizer):
    requires_fit = True

    def __init__(self):
        super().__init__()
        self.mean = None

    def fit(self, frames, *, trainer=None):
        if len(frames) == 0:
            raise DataError("nothing to fit on")
        self.mean = torch.stack([frames[i].images.mean() for i in range(len(frames))]).mean()

    def state_dict(self):
        return {"mean": self.mean}

    def load_state_dict(self, state):
        self.mean = state["mean"]


class PickySynthesizer(BoringSynthesizer):
    """Refuses a value its signature allows: only building it finds out."""

    def __init__(self, strength: float = 1.0):
        super().__init__()
        if strength <= 0:
            raise ValueError(f"strength must be positive, got {strength}")


def make_registry():
    reg = Registry([], disabled=())
    reg.register("datasets", "boring", RenderableBoring)
    reg.register("datasets", "recorded", RecordedBoring)
    reg.register("bev_models", "boring", BoringBEVModel)
    reg.register("synthesizers", "boring", BoringSynthesizer)
    reg.register("synthesizers", "learned", FittedSynthesizer)
    reg.register("synthesizers", "picky", PickySynthesizer)
    return reg


RECIPE = """
name: r
seed: 1
data: {adapter: boring, options: {num_frames: 6}, test_split: val}
rigs:
  source: {preset: nuscenes_front, resize: [64, 32]}
  sweeps: [{pitch: [-4, 4]}]
grid: {x: [0, 16], y: [-8, 8], resolution: 1.0}
model: {name: boring, options: {channels: 4}}
synthesizers:
  boring: {name: boring}
  learned: {name: learned}
experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug}
  - {kind: nvs, synthesizer: boring, fractions: [0.5]}
  - {kind: nvs, synthesizer: learned, fractions: [1.0], multi_rig: true}
  - {kind: oracle}
train: {max_steps: 2, batch_size: 2}
trainer: {enable_progress_bar: false, accelerator: cpu}
outputs: {examples: 1, plots: false}
"""


@pytest.fixture
def recipe_file(tmp_path) -> Path:
    path = tmp_path / "r.yaml"
    path.write_text(RECIPE)
    return path


def load(path, overrides=()):
    recipe = load_recipe(path, list(overrides), registry=make_registry())
    return recipe, build_plan(recipe)


def run(path, out, overrides=(), **kw):
    recipe, plan = load(path, overrides)
    return execute(plan, recipe, out, quiet=True, **kw), plan


def test_every_experiment_runs_then_a_second_run_only_reports(recipe_file, tmp_path):
    out = tmp_path / "out"
    summary, plan = run(recipe_file, out)
    assert set(summary["ran"]) == set(plan.ids)
    folders = stage_folders(plan, out)
    assert all(folders[s.id] is not None for s in plan if s.kind != "report")
    rows = json.loads((out / "results.json").read_text())["results"]
    assert len(rows) == len(plan.of_kind("evaluate"))
    assert {r["method"] for r in rows} == {"source", "source_star", "extrinsic_aug", "nvs_boring@0.5",
                                           "nvs_learned_multi@1", "oracle"}
    for name in ("results.csv", "report.md", "report.html"):
        assert (out / name).is_file()
    # The checkpoint is plain tensors and strings.
    blob = torch.load(folders["train/source"] / MODEL_FILE, weights_only=True)
    assert set(blob) == {"state_dict", "vrkit_model"}
    # Half the source frames were transformed for the single-rig nvs run: 6 -> 3.
    done = json.loads((folders["transform/boring/pitch-4/0.5"] / DONE).read_text())
    assert done["summary"]["frames"] == 3 and done["summary"]["of"] == 6

    again, _ = run(recipe_file, out)
    assert again["ran"] == ["report"]
    assert set(again["reused"]) == set(plan.ids) - {"report"}


SMALL = ["experiments=[{kind: source}, {kind: nvs, synthesizer: learned, fractions: [0.5]}]", "rigs.sweeps=[{pitch: [4]}]"]


def test_changing_training_reruns_only_what_depends_on_it(recipe_file, tmp_path):
    out = tmp_path / "out"
    run(recipe_file, out, SMALL)
    _, before = load(recipe_file, SMALL)
    summary, after = run(recipe_file, out, [*SMALL, "train.lr=0.002"])
    changed = {s.id for s in after if before[s.id].key != s.key}
    assert set(summary["ran"]) == changed | {"report"}
    assert {s.split("/")[0] for s in summary["ran"]} == {"train", "evaluate", "report"}
    assert not any(s.startswith(("prepare/", "transform/", "fit/")) for s in summary["ran"])


def test_two_recipes_share_one_stage_store_and_keep_their_reports_apart(recipe_file, tmp_path):
    # As paper_table1 and paper_table1_cvt: the same data, fits and transforms, another model.
    shared = tmp_path / "shared" / "stages"
    first, plan = run(recipe_file, tmp_path / "a", [*SMALL, f"outputs.stages={shared}"])
    assert (shared).is_dir() and not (tmp_path / "a" / "stages").exists()
    found = stage_folders(plan, tmp_path / "a", load(recipe_file, [*SMALL, f"outputs.stages={shared}"])[0])
    assert all(found[s.id] is not None and found[s.id].is_relative_to(shared) for s in plan if s.kind != "report")
    other = [*SMALL, f"outputs.stages={shared}", "name=other", "model.options.channels=6"]
    second, other_plan = run(recipe_file, tmp_path / "b", other)
    common = {s.id for s in other_plan if s.kind != "report" and plan[s.id].key == s.key}
    assert common and {s.split("/")[0] for s in common} >= {"prepare", "fit", "transform"}
    assert set(second["reused"]) == common and not any(s.startswith(("prepare/", "fit/", "transform/")) for s in second["ran"])
    for folder, name, its_plan in ((tmp_path / "a", "r", plan), (tmp_path / "b", "other", other_plan)):
        results = json.loads((folder / "results.json").read_text())
        # each report reads its evaluations from the shared store, not from <run folder>/stages
        assert results["recipe"] == name and not results["missing"]
        assert len(results["results"]) == len(its_plan.of_kind("evaluate"))
    # a stages folder that holds someone's files is refused, as a run folder is, before anything is written
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("mine")
    with pytest.raises(ConfigError) as info:
        run(recipe_file, tmp_path / "c", [*SMALL, f"outputs.stages={tmp_path / 'notes'}"])
    assert str(info.value) == (f"outputs.stages: stage folder {tmp_path / 'notes'} holds files vrkit did not write ('todo.txt'); "
                               "use an empty folder or an earlier run's stages folder")
    assert sorted(p.name for p in (tmp_path / "notes").iterdir()) == ["todo.txt"] and not (tmp_path / "c").exists()


def test_a_fit_draws_no_progress_bar_into_a_log_unless_the_recipe_asks(recipe_file, tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(FittedSynthesizer, "fit", lambda self, frames, trainer=None: seen.append(dict(trainer)) or setattr(self, "mean", torch.tensor(0.5)))
    plain = tmp_path / "plain.yaml"
    plain.write_text(RECIPE.replace("trainer: {enable_progress_bar: false, accelerator: cpu}", "trainer: {accelerator: cpu}"))
    for interactive, path, expected in ((False, plain, False), (True, plain, True), (True, recipe_file, False)):
        monkeypatch.setattr(stage_mod, "_interactive", lambda v=interactive: v)
        recipe, plan = load(path, SMALL)
        execute(plan.select([s.id for s in plan if s.kind == "fit"], with_deps=True), recipe, tmp_path / f"out{len(seen)}", quiet=True)
        assert seen[-1]["enable_progress_bar"] is expected


def test_an_interrupted_run_resumes_and_keeps_finished_stages(recipe_file, tmp_path, monkeypatch):
    out = tmp_path / "out"
    real = stage_mod.RUNNERS["train"]
    calls = []

    def flaky(ctx):
        calls.append(ctx.stage.id)
        if len(calls) == 2:
            (ctx.out / "partial.bin").write_bytes(b"half")  # half-written output, then Ctrl-C
            raise KeyboardInterrupt
        return real(ctx)

    monkeypatch.setitem(stage_mod.RUNNERS, "train", flaky)
    small = ["experiments=[{kind: source}, {kind: oracle}]", "rigs.sweeps=[{pitch: [4]}]"]
    with pytest.raises(KeyboardInterrupt):
        run(recipe_file, out, small)
    monkeypatch.setitem(stage_mod.RUNNERS, "train", real)
    assert not list((out / "stages").glob("*/.tmp-*")), "the interrupted stage's temporary folder is removed"
    recipe, plan = load(recipe_file, small)
    done_before = {k for k, v in stage_folders(plan, out).items() if v is not None}
    assert calls[0] in done_before and calls[1] not in done_before
    summary, _ = run(recipe_file, out, small)
    assert not (set(summary["ran"]) & done_before)
    assert calls[1] in summary["ran"]


def test_a_folder_without_done_marker_is_never_trusted(recipe_file, tmp_path):
    out = tmp_path / "out"
    recipe, plan = load(recipe_file)
    stage = plan["prepare/source/train"]
    store = StageStore(out / "stages")
    fake = store.folder(stage.kind, stage.id, stage.key)
    fake.mkdir(parents=True)
    (fake / "frames.pt").write_bytes(b"garbage from a killed process")
    assert store.find(stage.key) is None
    summary = execute(build_plan(recipe).select("prepare/source/train"), recipe, out, quiet=True)
    assert summary["ran"] == ["prepare/source/train"]
    found = store.find(stage.key)
    assert found is not None and (found / DONE).is_file()


def test_only_needs_finished_dependencies(recipe_file, tmp_path):
    out = tmp_path / "out"
    recipe, plan = load(recipe_file)
    with pytest.raises(ConfigError, match="needs 'train/source'.*--with-deps"):
        execute(plan.select("evaluate/source/source"), recipe, out, quiet=True)
    summary = execute(plan.select("evaluate/source/source", with_deps=True), recipe, out, quiet=True)
    assert set(summary["ran"]) == {"prepare/source/train", "prepare/source/test", "train/source", "evaluate/source/source"}
    # Now the dependencies exist, so the next job may run a sibling evaluation alone.
    with pytest.raises(ConfigError, match="prepare/pitch-4/test"):
        execute(plan.select("evaluate/source/pitch-4"), recipe, out, quiet=True)
    # The report runs on what is finished and lists the rest.
    execute(plan.select("report"), recipe, out, quiet=True)
    results = json.loads((out / "results.json").read_text())
    assert [r["rig"] for r in results["results"]] == ["source"]
    assert "evaluate/oracle/pitch-4" in results["missing"]


def test_a_target_rig_recorded_data_cannot_produce_is_one_clear_error(recipe_file, tmp_path):
    with pytest.raises(ConfigError, match="oracle needs training frames"):  # refused before anything runs
        load(recipe_file, ["data.adapter=recorded"])
    out = tmp_path / "out"
    recipe, plan = load(recipe_file, ["data.adapter=recorded", "experiments=[{kind: source}]"])
    with pytest.raises(UnsupportedRigError) as err:
        execute(plan, recipe, out, quiet=True)
    msg = str(err.value)
    assert "\n" not in msg and "pitch" in msg and "cannot" in msg
    # What finished before the failure is kept.
    assert stage_folders(plan, out)["prepare/source/train"] is not None


def test_a_synthesizer_that_needs_fitting_without_training_frames(recipe_file, tmp_path):
    recipe, plan = load(recipe_file, ["data.options.train_frames=0"])
    with pytest.raises(DataError, match="no frames"):
        execute(plan.select("fit/learned", with_deps=True), recipe, tmp_path / "out", quiet=True)


def test_unwritable_output_folder(recipe_file, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    recipe, plan = load(recipe_file)
    with pytest.raises(OutputError, match="cannot write"):
        execute(plan, recipe, blocker / "out", quiet=True)


def test_a_write_error_inside_a_stage_keeps_earlier_outputs(recipe_file, tmp_path, monkeypatch):
    out = tmp_path / "out"
    recipe, plan = load(recipe_file)

    def disk_full(ctx):
        raise OSError(28, "No space left on device")

    monkeypatch.setitem(stage_mod.RUNNERS, "train", disk_full)
    with pytest.raises(OutputError, match="No space left on device"):
        execute(plan, recipe, out, quiet=True)
    folders = stage_folders(plan, out)
    assert all(folders[s.id] is not None for s in plan.of_kind("prepare"))
    assert not list((out / "stages").glob("*/.tmp-*"))


def test_transform_choice_counts_and_is_seeded():
    chosen, which = transform_choice(10, 0.5, 1, seed=0)
    assert len(chosen) == 5 and len(set(chosen.tolist())) == 5 and (which == 0).all()
    again, _ = transform_choice(10, 0.5, 1, seed=0)
    assert np.array_equal(chosen, again)
    all_frames, targets = transform_choice(10, 1.0, 3, seed=0)
    assert all_frames.tolist() == list(range(10)) and set(targets.tolist()) <= {0, 1, 2}
    assert len(transform_choice(3, 0.01, 1, seed=0)[0]) == 1  # never zero frames


def test_example_frames_are_spread_over_the_test_set(recipe_file, tmp_path):
    from vrkit.runner.stages import EXAMPLES_FILE, example_indices

    assert example_indices(10, 4) == [0, 3, 6, 9]
    assert example_indices(3, 5) == [0, 1, 2] and example_indices(0, 4) == [] and example_indices(7, 0) == []
    recipe, plan = load(recipe_file, ["experiments=[{kind: source}]", "outputs.examples=2"])
    out = tmp_path / "out"
    execute(plan, recipe, out, quiet=True)
    saved = torch.load(stage_folders(plan, out)["evaluate/source/source"] / EXAMPLES_FILE, weights_only=True)
    assert saved["index"] == [0, 5] and saved["prob"].shape[0] == 2  # first and last of the 6 frames
    assert (out / "examples" / "bev_source.png").is_file()


# -- a misbehaving plugin at run time: one line naming the plugin and the stage ---------------------


class TransposedModel(BoringBEVModel):
    def forward(self, images, intrinsics, extrinsics):
        return super().forward(images, intrinsics, extrinsics).transpose(-1, -2).contiguous()


class Overbright(BoringSynthesizer):
    def synthesize_frame(self, frame, target):
        out = super().synthesize_frame(frame, target)
        return out.replace(images=out.images * 1.5 + 0.1)


class Crashes(BoringBEVModel):
    def forward(self, images, intrinsics, extrinsics):
        return {}["no such key"]


def _cli(tmp_path, monkeypatch, capsys, plugin_kind, plugin, overrides):
    import vrkit.registry
    from vrkit.cli.main import main

    reg = make_registry()
    reg.register(plugin_kind, "odd", plugin)
    monkeypatch.setattr(vrkit.registry, "default_registry", lambda: reg)
    path = tmp_path / "r.yaml"
    path.write_text(RECIPE.replace("grid: {x: [0, 16], y: [-8, 8]", "grid: {x: [0, 16], y: [-6, 6]"))
    capsys.readouterr()
    code = main(["run", str(path), "--out", str(tmp_path / "out"), *[a for o in overrides for a in ("--set", o)]])
    lines = capsys.readouterr().err.strip().splitlines()
    # progress lines, then exactly one error line: no traceback, no Lightning dump
    errors = [line for line in lines if not line.startswith(("[", "    ")) and "stage(s)" not in line]
    assert not any("Traceback" in line for line in lines), lines
    return code, errors


def test_a_model_with_the_wrong_output_shape_is_stopped_at_its_first_batch(tmp_path, monkeypatch, capsys):
    code, err = _cli(tmp_path, monkeypatch, capsys, "bev_models", TransposedModel,
                     ["model.name=odd", "experiments=[{kind: source}]"])
    assert code == 2 and len(err) == 1
    # The model as the recipe's registry knows it, not its class.
    assert err[0].startswith("vrkit: error: stage train/source: bev_models plugin 'odd' returned logits of shape "
                             "[2, 1, 12, 16] on its first batch (of 2); expected logits [B, C, X, Y] = [2, 1, 16, 12]")
    log = tmp_path / "out" / "logs" / "train-source.log"
    assert err[0].endswith(f"(full traceback in {log})") and "check_logits" in log.read_text()


def test_synthesized_images_outside_the_unit_range_are_refused(tmp_path, monkeypatch, capsys):
    code, err = _cli(tmp_path, monkeypatch, capsys, "synthesizers", Overbright,
                     ["synthesizers={odd: {name: odd}}", "experiments=[{kind: nvs, synthesizer: odd, fractions: [0.5]}]"])
    assert code == 2 and len(err) == 1
    assert err[0].startswith("vrkit: error: stage transform/odd/pitch-4/0.5: synthesizers plugin 'odd' returned images "
                             "with values in [0.1, ")
    assert "for source frame " in err[0] and "expected images in [0, 1] (full traceback in " in err[0]
    assert list((tmp_path / "out" / "logs").glob("transform-*.log"))


def test_a_previews_synthesized_images_outside_the_unit_range_name_the_plugin(tmp_path, monkeypatch, capsys):
    code, err = _cli(tmp_path, monkeypatch, capsys, "synthesizers", Overbright,
                     ["synthesizers={odd: {name: odd}}", "experiments=[{kind: source}, {kind: preview, synthesizer: odd}]"])
    assert code == 2 and len(err) == 1
    assert err[0].startswith("vrkit: error: stage transform/odd/pitch-4/preview: synthesizers plugin 'odd' returned images "
                             "with values in [0.1, ")


def test_an_exception_inside_a_plugin_is_one_line_and_a_log_file(tmp_path, monkeypatch, capsys):
    code, err = _cli(tmp_path, monkeypatch, capsys, "bev_models", Crashes, ["model.name=odd", "experiments=[{kind: source}]"])
    assert code == 2 and len(err) == 1
    log = tmp_path / "out" / "logs" / "train-source.log"
    assert err[0] == (f"vrkit: error: stage train/source: bev_models plugin 'odd' (test_runner.py:"
                      f"{err[0].split('test_runner.py:')[1].split(')')[0]}) raised KeyError: 'no such key' (full traceback in {log})")
    text = log.read_text()
    assert "Traceback" in text and "KeyError" in text and "def forward" not in err[0]
    assert (log.stat().st_mode & 0o777) == 0o644
    assert not list((tmp_path / "out" / "stages").glob("train/*"))  # nothing half-written


# -- the store checks what it reuses ---------------------------------------------------------------


def _dependents(plan, stage_id):
    out, todo = {stage_id}, [stage_id]
    while todo:
        current = todo.pop()
        for s in plan:
            if current in s.deps and s.id not in out:
                out.add(s.id)
                todo.append(s.id)
    return out


def _truncate(path):
    path.write_bytes(path.read_bytes()[: max(1, path.stat().st_size // 2)])


def _zero(path):
    path.write_bytes(b"\0" * path.stat().st_size)


def _edit_iou(path):
    metrics = json.loads(path.read_text())
    metrics["iou"] = 0.99
    path.write_text(json.dumps(metrics, indent=2))


@pytest.mark.parametrize("stage_id, name, damage", [
    ("train/source", MODEL_FILE, _truncate),
    ("prepare/source/train", "frames.pt", _zero),
    ("evaluate/source/pitch-4", "metrics.json", _edit_iou),
    ("evaluate/oracle/pitch+4", "examples.pt", lambda p: p.unlink()),
    ("train/oracle/pitch-4", DONE, _truncate),
], ids=["truncated-model", "zeroed-frames", "edited-metrics", "deleted-examples", "truncated-done"])
def test_damaged_outputs_are_redone_with_what_reads_them(recipe_file, tmp_path, capsys, stage_id, name, damage):
    out = tmp_path / "out"
    small = ["experiments=[{kind: source}, {kind: oracle}]"]
    _, plan = run(recipe_file, out, small)
    clean = json.loads((out / "results.json").read_text())["results"]
    folder = stage_folders(plan, out)[stage_id]
    damage(folder / name)
    capsys.readouterr()
    summary, _ = run(recipe_file, out, small)
    assert set(summary["ran"]) == _dependents(plan, stage_id) | {"report"}
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"vrkit: warning: {folder}: ") and err[0].endswith("running that stage again")
    assert json.loads((out / "results.json").read_text())["results"] == clean  # the same results as a clean run
    # and the next run trusts the redone outputs again
    again, _ = run(recipe_file, out, small)
    assert again["ran"] == ["report"]


def test_done_json_records_every_output_file(recipe_file, tmp_path):
    out = tmp_path / "out"
    _, plan = run(recipe_file, out, ["experiments=[{kind: source}]"])
    folder = stage_folders(plan, out)["train/source"]
    files = json.loads((folder / DONE).read_text())["files"]
    assert set(files) == {MODEL_FILE}
    assert files[MODEL_FILE]["size"] == (folder / MODEL_FILE).stat().st_size and len(files[MODEL_FILE]["sha256"]) == 64


def test_a_folder_holding_other_files_is_not_a_run_folder(recipe_file, tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("mine")
    with pytest.raises(ConfigError) as info:
        run(recipe_file, home)
    assert str(info.value) == (f"outputs.dir: output folder {home} holds files vrkit did not write ('thesis.tex'); "
                               "use an empty folder or an earlier run's folder")
    assert sorted(p.name for p in home.iterdir()) == ["thesis.tex"]


def test_a_file_is_neither_a_run_folder_nor_a_stage_store_and_nothing_is_written(recipe_file, tmp_path):
    a_file = tmp_path / "results.txt"
    a_file.write_text("mine")
    with pytest.raises(ConfigError) as info:
        run(recipe_file, a_file)
    assert str(info.value) == (f"outputs.dir: output folder {a_file} is a file, not a folder; "
                               "use an empty folder or an earlier run's folder")
    out = tmp_path / "out"
    with pytest.raises(ConfigError) as info:
        run(recipe_file, out, [f"outputs.stages={a_file}"])
    assert str(info.value) == (f"outputs.stages: stage folder {a_file} is a file, not a folder; "
                               "use an empty folder or an earlier run's stages folder")
    # a stage store that cannot be created is refused before the run folder is made
    with pytest.raises(OutputError, match="cannot write"):
        run(recipe_file, out, [f"outputs.stages={a_file / 'stages'}"])
    assert a_file.read_text() == "mine" and not out.exists()


def test_an_option_value_a_plugin_refuses_fails_the_run_before_any_stage(recipe_file, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ConfigError) as info:
        run(recipe_file, out, ["model.options.channels=-2"])
    assert str(info.value).startswith("--set: model.options: bev_models plugin 'boring' refused its options {'channels': -2}: "
                                      "RuntimeError: ")
    with pytest.raises(ConfigError) as info:
        run(recipe_file, out, ["synthesizers.boring={name: picky, options: {strength: -1}}"])
    assert str(info.value) == ("--set: synthesizers.boring.options: synthesizers plugin 'picky' refused its options "
                               "{'strength': -1}: ValueError: strength must be positive, got -1")
    # options from the recipe file and from --set: the plugin does not say which it refused, so both are named
    recipe_file.write_text(RECIPE.replace("options: {channels: 4}", "options: {channels: -2}"))
    with pytest.raises(ConfigError) as info:
        run(recipe_file, out, ["model.options.depths=[2.0, 4.0]"])
    assert str(info.value).startswith(f"{recipe_file}, --set: model.options: bev_models plugin 'boring' refused its options ")
    recipe_file.write_text(RECIPE)
    assert not out.exists()
    # a value the plugin accepts runs as before
    summary, _ = run(recipe_file, out, ["experiments=[{kind: nvs, synthesizer: boring, fractions: [0.5]}]",
                                        "synthesizers.boring={name: picky, options: {strength: 2}}"])
    assert any(s.startswith("transform/boring") for s in summary["ran"])


def test_a_data_set_that_cannot_be_opened_fails_the_run_before_anything_is_written(recipe_file, tmp_path):
    class Unreadable(RenderableBoring):
        def __init__(self, num_frames: int = 6):
            raise FileNotFoundError(2, "No such file or directory", "/data/tables.json")

    reg = make_registry()
    reg.register("datasets", "unreadable", Unreadable)
    recipe = load_recipe(recipe_file, ["data.adapter=unreadable"], registry=reg)
    out = tmp_path / "out"
    with pytest.raises(ConfigError) as info:
        execute(build_plan(recipe), recipe, out, quiet=True)
    assert str(info.value) == (f"{recipe_file}: data.options: datasets plugin 'unreadable' refused its options {{'num_frames': 6}}: "
                               "FileNotFoundError: [Errno 2] No such file or directory: '/data/tables.json'")
    assert not out.exists()
    # a split the data set lacks is found before any stage too
    with pytest.raises(DataError) as info:
        run(recipe_file, out, ["data.test_split=tset"])
    assert str(info.value).startswith("data.adapter 'boring' has no split 'tset'; it offers [")
    assert not out.exists()


def test_a_refused_only_leaves_no_output_folder(recipe_file, tmp_path):
    recipe, plan = load(recipe_file)
    out = tmp_path / "never"
    with pytest.raises(ConfigError, match="is not finished"):
        execute(plan.select("train/source"), recipe, out, quiet=True)
    assert not out.exists()


def test_a_done_json_written_before_file_records_is_still_trusted(recipe_file, tmp_path, capsys):
    out = tmp_path / "out"
    small = ["experiments=[{kind: source}]"]
    _, plan = run(recipe_file, out, small)
    done = stage_folders(plan, out)["train/source"] / DONE
    record = json.loads(done.read_text())
    del record["files"]
    done.write_text(json.dumps(record))
    capsys.readouterr()
    summary, _ = run(recipe_file, out, small)
    assert summary["ran"] == ["report"] and "warning" not in capsys.readouterr().err


def test_lightning_bar_only_on_a_terminal(monkeypatch):
    import io
    import sys

    from vrkit.runner import stages

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert stages._interactive() is False  # a log file gets no per-step redraws
    monkeypatch.setattr(sys, "stderr", Terminal())
    assert stages._interactive() is True


def test_time_left_starts_from_the_seconds_earlier_runs_recorded(recipe_file, tmp_path):
    import io

    out = tmp_path / "out"
    _, plan = run(recipe_file, out, ["experiments=[{kind: source}]"])
    done = stage_folders(plan, out)["train/source"] / DONE
    record = json.loads(done.read_text())
    done.write_text(json.dumps({**record, "seconds": 3600.0}))  # as if training took an hour
    recipe, plan = load(recipe_file, ["experiments=[{kind: source}, {kind: extrinsic_aug}]"])
    stream = io.StringIO()
    execute(plan, recipe, out, stream=stream)
    first = next(line for line in stream.getvalue().splitlines() if line.startswith("[1/"))
    # one more training (an hour, as recorded), seconds of evaluations and the report's guessed 5 s
    assert first.startswith("[1/") and "train/extrinsic_aug ... (about 1h00m left)" in first, first


def test_progress_counts_what_is_left_by_kind_prefers_this_runs_durations_and_shares_them_over_the_workers():
    from vrkit.runner.progress import Progress

    progress = Progress(["train", "train", "evaluate"], quiet=True, parallel=2)
    assert progress.remaining() == (120.0 + 120.0 + 2.0) / 2  # nothing known: the first guesses
    progress.recorded("train", 600.0)
    progress.recorded("train", 400.0)
    progress.recorded("evaluate", 4.0)
    assert progress.remaining() == (500.0 + 500.0 + 4.0) / 2
    progress.finish("evaluate", 3.0)  # out of plan order, as under --parallel: two trainings remain
    assert progress.remaining() == (500.0 + 500.0) / 2
    progress.finish("train", 300.0)  # this run's own measurement replaces the records
    assert progress.remaining() == 300.0 / 2
