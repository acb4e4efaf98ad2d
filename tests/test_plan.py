"""The stage plan: kinds, ids, topological order, dedupe, keys that change only with what they depend on."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from vrkit.errors import ConfigError
from vrkit.recipes import STAGE_KINDS, build_plan, load_recipe

REPO = Path(__file__).resolve().parents[1]

# The registry and recipe are also written into a script for the cross-process test: keep them plain.
REGISTRY_CODE = """
from vrkit.registry import Registry
from vrkit.testing.boring import BoringBEVModel, BoringDataset, BoringSynthesizer

class RenderableDataset(BoringDataset):
    renders_any_rig = True

    def __init__(self, **options):
        super().__init__()

class FittedSynthesizer(BoringSynthesizer):
    requires_fit = True

    def __init__(self, iterations=1):
        super().__init__()
        self.iterations = iterations

    def fit(self, frames, *, trainer=None):
        pass

def make_registry():
    reg = Registry([], disabled=())
    reg.register("datasets", "procedural", RenderableDataset)
    reg.register("bev_models", "lss", BoringBEVModel)
    reg.register("synthesizers", "homography", BoringSynthesizer)
    reg.register("synthesizers", "learned", FittedSynthesizer)
    return reg
"""
_namespace: dict = {}
exec(REGISTRY_CODE, _namespace)
make_registry = _namespace["make_registry"]

RECIPE = """
name: p
seed: 3
data: {adapter: procedural, options: {num_frames: 4}}
rigs:
  source: {preset: nuscenes_front, resize: [176, 96]}
  sweeps: [{pitch: [-4, 4]}]
grid: {x: [0, 50], y: [-25, 25], resolution: 0.5}
model: {name: lss}
synthesizers:
  homography: {name: homography}
  learned: {name: learned}
experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug, bounds: {pitch: [-10, 10]}}
  - {kind: nvs, synthesizer: homography, fractions: [0.5, 1.0]}
  - {kind: nvs, synthesizer: learned, fractions: [0.5], multi_rig: true}
  - {kind: oracle}
train: {max_steps: 10, batch_size: 2}
outputs: {dir: out}
"""


@pytest.fixture
def recipe_file(tmp_path) -> Path:
    path = tmp_path / "p.yaml"
    path.write_text(RECIPE)
    return path


def plan_of(path, overrides=()):
    return build_plan(load_recipe(path, overrides, registry=make_registry()))


def test_stages_of_every_kind_with_readable_ids(recipe_file):
    plan = plan_of(recipe_file)
    assert set(plan.ids) == {
        "prepare/source/train", "prepare/source/test", "prepare/pitch-4/test", "prepare/pitch+4/test",
        "prepare/pitch-4/train", "prepare/pitch+4/train",
        "fit/learned",
        "transform/homography/pitch-4/0.5", "transform/homography/pitch+4/0.5",
        "transform/homography/pitch-4/1", "transform/homography/pitch+4/1",
        "transform/learned/multi/0.5",
        "train/source", "train/extrinsic_aug",
        "train/nvs_homography/pitch-4/0.5", "train/nvs_homography/pitch+4/0.5",
        "train/nvs_homography/pitch-4/1", "train/nvs_homography/pitch+4/1",
        "train/nvs_learned_multi/0.5", "train/oracle/pitch-4", "train/oracle/pitch+4",
        "evaluate/source/source", "evaluate/source/pitch-4", "evaluate/source/pitch+4",
        "evaluate/source_star/pitch-4", "evaluate/source_star/pitch+4",
        "evaluate/extrinsic_aug/source", "evaluate/extrinsic_aug/pitch-4", "evaluate/extrinsic_aug/pitch+4",
        "evaluate/nvs_homography/pitch-4/0.5", "evaluate/nvs_homography/pitch+4/0.5",
        "evaluate/nvs_homography/pitch-4/1", "evaluate/nvs_homography/pitch+4/1",
        "evaluate/nvs_learned_multi/source/0.5",
        "evaluate/nvs_learned_multi/pitch-4/0.5", "evaluate/nvs_learned_multi/pitch+4/0.5",
        "evaluate/oracle/pitch-4", "evaluate/oracle/pitch+4",
        "report",
    }
    assert plan.counts() == {"prepare": 6, "fit": 1, "transform": 5, "train": 9, "evaluate": 17, "report": 1}
    assert plan.summary() == "39 stages: 6 prepare, 1 fit, 5 transform, 9 train, 17 evaluate, 1 report"


def test_dependencies_and_topological_order(recipe_file):
    plan = plan_of(recipe_file)
    seen: set[str] = set()
    for stage in plan:
        assert set(stage.deps) <= seen, stage.id
        seen.add(stage.id)
    assert [STAGE_KINDS.index(s.kind) for s in plan] == sorted(STAGE_KINDS.index(s.kind) for s in plan)
    # source* is the source model (one train stage) evaluated with the source calibration
    star = plan["evaluate/source_star/pitch-4"]
    assert star.deps == ("train/source", "prepare/pitch-4/test")
    assert star.inputs["calibration"] is not None and plan["evaluate/source/pitch-4"].inputs["calibration"] is None
    assert star.key != plan["evaluate/source/pitch-4"].key
    # only the synthesizer that requires fitting gets a fit stage, and its transforms depend on it
    assert plan["fit/learned"].deps == ("prepare/source/train",)
    assert plan["transform/learned/multi/0.5"].deps == ("prepare/source/train", "fit/learned")
    assert plan["transform/learned/multi/0.5"].info["targets"] == ["pitch-4", "pitch+4"]
    assert plan["transform/homography/pitch-4/0.5"].deps == ("prepare/source/train",)
    assert plan["train/nvs_homography/pitch-4/0.5"].deps == ("prepare/source/train", "transform/homography/pitch-4/0.5")
    assert plan["train/oracle/pitch+4"].deps == ("prepare/pitch+4/train",)
    assert plan["prepare/pitch+4/train"].inputs["split"] == "train"
    assert len(plan["report"].deps) == 17 and all(d.startswith("evaluate/") for d in plan["report"].deps)
    info = plan["evaluate/nvs_homography/pitch+4/1"].info
    assert info["experiment"] == "nvs_homography" and info["rig"] == "pitch+4" and info["fraction"] == 1.0
    assert info["deltas"]["pitch"] == pytest.approx(0.0698131700797732)


def diff(a, b) -> set[str]:
    return {i for i in a.ids if a[i].key != b[i].key}


def test_a_data_version_bump_redoes_the_prepared_data_and_what_follows(recipe_file, monkeypatch):
    base = plan_of(recipe_file)
    cls = _namespace["RenderableDataset"]
    monkeypatch.setattr(cls, "data_version", "world-2", raising=False)
    bumped = plan_of(recipe_file)
    # Every stage reads prepared data, directly or through what it depends on.
    assert diff(base, bumped) == set(base.ids)
    monkeypatch.setattr(cls, "data_version", "", raising=False)
    assert diff(base, plan_of(recipe_file)) == set()  # no version declared: the keys of before


def test_changing_train_changes_only_train_evaluate_and_report(recipe_file):
    base = plan_of(recipe_file)
    changed = plan_of(recipe_file, ["train.lr=0.01"])
    assert base.ids == changed.ids
    kinds = {base[i].kind for i in diff(base, changed)}
    assert kinds == {"train", "evaluate", "report"}
    assert diff(base, changed) == {s.id for s in base if s.kind in ("train", "evaluate", "report")}
    # settings that do not change results do not change keys
    assert diff(base, plan_of(recipe_file, ["train.num_workers=3", "trainer.enable_progress_bar=false"])) == set()


def test_other_sections_change_only_their_dependents(recipe_file):
    base = plan_of(recipe_file)
    assert diff(base, plan_of(recipe_file, ["outputs.examples=9"])) == {"report"}
    assert diff(base, plan_of(recipe_file, ["data.options.num_frames=5"])) == set(base.ids)
    # Prepared data holds labels rasterised on the grid (renders themselves are cached by the adapter).
    grid = diff(base, plan_of(recipe_file, ["grid.x=[0, 40]"]))
    assert grid == set(base.ids)
    visibility = diff(base, plan_of(recipe_file, ["grid.min_visibility=0.2"]))
    assert {base[i].kind for i in visibility} == {"train", "evaluate", "report"}
    synth = diff(base, plan_of(recipe_file, ["synthesizers.learned.options={iterations: 2}"]))
    assert synth == {"fit/learned", "transform/learned/multi/0.5", "train/nvs_learned_multi/0.5",
                     "evaluate/nvs_learned_multi/source/0.5", "evaluate/nvs_learned_multi/pitch-4/0.5", "evaluate/nvs_learned_multi/pitch+4/0.5", "report"}
    seed = diff(base, plan_of(recipe_file, ["seed=4"]))
    assert not any(base[i].kind == "prepare" for i in seed) and "fit/learned" in seed


def test_adding_a_target_keeps_existing_keys(recipe_file):
    base = plan_of(recipe_file)
    more = plan_of(recipe_file, ["rigs.sweeps=[{pitch: [-4, 4, 8]}]"])
    assert set(base.ids) < set(more.ids)
    assert "prepare/pitch+8/test" in more and "train/oracle/pitch+8" in more
    # the multi-rig experiment now spans three rigs, and the report lists more: everything else is unchanged
    changed = {i for i in base.ids if base[i].key != more[i].key}
    assert changed == {"transform/learned/multi/0.5", "train/nvs_learned_multi/0.5",
                       "evaluate/nvs_learned_multi/source/0.5", "evaluate/nvs_learned_multi/pitch-4/0.5", "evaluate/nvs_learned_multi/pitch+4/0.5", "report"}


def test_each_seed_gets_its_own_seeded_stages_and_keeps_its_keys(recipe_file):
    single = plan_of(recipe_file, ["seeds=[3]"])
    assert single.keys == plan_of(recipe_file).keys  # seeds: [seed] is the plain recipe
    many = plan_of(recipe_file, ["seeds=[3, 5]"])
    prepared = {s.id for s in single if s.kind == "prepare"}
    assert {s.id for s in many if s.kind == "prepare"} == prepared  # data does not depend on the seed
    for s in single:
        if s.kind in ("prepare", "report"):
            continue
        # seed 3's stages are the same work, under ids that say the seed; seed 5 has its own
        assert many[f"{s.id}/seed3"].key == s.key
        assert many[f"{s.id}/seed5"].key != s.key
        assert many[f"{s.id}/seed5"].info["seed"] == 5
    assert len(many) == 2 * len(single) - len(prepared) - 1
    # adding a third seed keeps the keys of the first two
    three = plan_of(recipe_file, ["seeds=[3, 5, 7]"])
    assert all(three[i].key == many[i].key for i in many.ids if i != "report")
    with pytest.raises(ConfigError, match=r"seeds.*seed 5 is listed twice"):
        plan_of(recipe_file, ["seeds=[5, 5]"])


def test_a_validation_split_evaluates_each_fraction_of_an_nvs_model(recipe_file):
    plan = plan_of(recipe_file, ["data.val_split=val"])
    val = [s for s in plan if s.kind == "evaluate" and s.info["split"] == "val"]
    # only nvs_homography has several fractions: its four models, each on its own target's val frames
    assert sorted(s.id for s in val) == sorted(f"evaluate/nvs_homography/{t}/{f}/val" for t in ("pitch-4", "pitch+4") for f in ("0.5", "1"))
    assert {s.deps[1] for s in val} == {"prepare/pitch-4/val", "prepare/pitch+4/val"}
    assert plan["prepare/pitch-4/val"].info["split"] == "val"
    # the test evaluations are unchanged by it
    base = plan_of(recipe_file)
    assert all(plan[s.id].key == s.key for s in base if s.kind != "report")


def test_renaming_changes_ids_not_work(recipe_file):
    base = plan_of(recipe_file)
    renamed = plan_of(recipe_file, ["experiments[5].name=upper_bound"])
    assert renamed["train/upper_bound/pitch-4"].key == base["train/oracle/pitch-4"].key
    assert renamed["report"].key != base["report"].key


def test_identical_work_is_one_stage(tmp_path):
    path = tmp_path / "d.yaml"
    path.write_text(RECIPE.replace("  - {kind: source_star}\n", "  - {kind: source_star}\n  - {kind: source, name: again}\n"))
    plan = plan_of(path)
    assert "train/again" not in plan and "evaluate/again/source" not in plan
    assert plan.counts()["train"] == 9


def test_keys_are_stable_across_processes(recipe_file, tmp_path):
    script = tmp_path / "keys.py"
    script.write_text(REGISTRY_CODE + textwrap.dedent(f"""
        import json, sys
        from vrkit.recipes import build_plan, load_recipe
        plan = build_plan(load_recipe({str(recipe_file)!r}, registry=make_registry()))
        print(json.dumps(plan.keys))
    """))
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, check=True, cwd=tmp_path)
    assert json.loads(out.stdout) == plan_of(recipe_file).keys


def test_select_patterns_and_dependencies(recipe_file):
    plan = plan_of(recipe_file)
    only = plan.select("train/oracle/*")
    assert only.ids == ("train/oracle/pitch-4", "train/oracle/pitch+4")
    with_deps = plan.select(["evaluate/source_star/pitch-4"], with_deps=True)
    assert with_deps.ids == ("prepare/source/train", "prepare/pitch-4/test", "train/source",
                             "evaluate/source_star/pitch-4")
    assert plan.select("report", with_deps=True).ids == plan.ids
    # a selected stage still knows its inputs' keys
    assert only["train/oracle/pitch-4"].dep_keys == (plan["prepare/pitch-4/train"].key,)
    with pytest.raises(ConfigError, match=r"no stage matches 'trian/\*'; stage ids look like prepare/\.\.\."):
        plan.select("trian/*")


def test_without_drops_what_only_the_dropped_stages_needed(recipe_file):
    plan = plan_of(recipe_file)
    oracle = plan.without(["evaluate/oracle/pitch-4"])
    # its model and the target's training set served nothing else; the report stays
    assert set(plan.ids) - set(oracle.ids) == {"evaluate/oracle/pitch-4", "train/oracle/pitch-4", "prepare/pitch-4/train"}
    assert "report" in oracle
    # the multi-rig model: its three evaluations take the model, its transform and the fit with them;
    # the source training set and the targets' test sets serve other stages and stay
    multi = [s.id for s in plan if s.id.startswith("evaluate/nvs_learned_multi/")]
    assert set(plan.ids) - set(plan.without(multi).ids) == {
        *multi, "train/nvs_learned_multi/0.5", "transform/learned/multi/0.5", "fit/learned"}
    # one of the source model's evaluations is not enough to drop the model
    assert set(plan.ids) - set(plan.without(["evaluate/source/pitch-4"]).ids) == {"evaluate/source/pitch-4"}
    # every evaluation: nothing is left to compute but the report
    assert plan.without([s.id for s in plan.of_kind("evaluate")]).ids == ("report",)
    # a stage chosen for itself (nothing in the plan depends on it) stays
    assert plan.select("train/oracle/*").without(["evaluate/oracle/pitch-4"]).ids == plan.select("train/oracle/*").ids
    assert [s.id for s in oracle] == [i for i in plan.ids if i in set(oracle.ids)]  # order kept


def test_format_is_a_table_with_a_summary(recipe_file):
    plan = plan_of(recipe_file)
    text = plan.format()
    lines = text.splitlines()
    assert lines[0].split() == ["STAGE", "KIND", "DEPENDS", "ON", "KEY"]
    assert len(lines) == len(plan) + 3
    row = next(line for line in lines if line.startswith("train/oracle/pitch-4 "))
    assert row.split() == ["train/oracle/pitch-4", "train", "prepare/pitch-4/train", plan["train/oracle/pitch-4"].key]
    assert "17 stages (evaluate)" in text
    assert lines[-1] == "plan for p: " + plan.summary()
    assert json.loads(json.dumps(plan.to_dict()))["counts"]["evaluate"] == 17


def test_shipped_recipes_plan(tmp_path):
    # The stand-in "lss" (BoringBEVModel) takes other options than the real one: drop them here.
    real_options = ["model.options={}"]
    plan = plan_of(REPO / "recipes" / "pitch_sweep.yaml", real_options)
    # 9 test rigs + source and 2 oracle training rigs; source, extrinsic_aug, multi-rig nvs, 2 oracles.
    assert plan.counts() == {"prepare": 12, "fit": 0, "transform": 1, "train": 5, "evaluate": 37, "report": 1}
    smoke = plan_of(REPO / "recipes" / "smoke.yaml")
    assert smoke.counts()["train"] == 3
    # smoke renders a smaller world, so it shares no data with the main job...
    assert smoke["prepare/source/train"].key != plan["prepare/source/train"].key
    # ...while two recipes differing only in training share all their data
    short = plan_of(REPO / "recipes" / "pitch_sweep.yaml", [*real_options, "train.max_steps=10"])
    assert all(short[s.id].key == s.key for s in plan.of_kind("prepare"))


def test_a_plugin_upgrade_changes_the_keys_of_what_it_produced(recipe_file):
    from dataclasses import replace

    recipe = load_recipe(recipe_file, registry=make_registry())
    base = build_plan(recipe)
    upgraded = build_plan(replace(recipe, model=replace(recipe.model, version="2.0")))
    assert {base[i].kind for i in diff(base, upgraded)} == {"train", "evaluate", "report"}
    data = build_plan(replace(recipe, data=replace(recipe.data, adapter=replace(recipe.data.adapter, version="2.0"))))
    assert diff(base, data) == set(base.ids)
