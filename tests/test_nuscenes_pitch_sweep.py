"""recipes/nuscenes_pitch_sweep.yaml end to end: train on a nuScenes-format data set given by path,
evaluate in the built-in world across pitch changes, with the domain gap in the report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vrkit.errors import ConfigError
from vrkit.recipes import build_plan, load_recipe
from vrkit.recipes.plan import TRAIN_DATA
from vrkit.runner import execute

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "nuscenes_pitch_sweep.yaml"

TINY_WORLD = "{scenes: {train: 1, test: 1}, frames_per_scene: 2, image_size: [64, 32], blocks: 1, moving_vehicles: 3, pedestrians: 0, lidar: false}"


def tiny(root: Path) -> list[str]:
    return [
        f"data.options.root={root}", "data.options.version=v1.0-vrkit", "data.options.ego_frame=camera", "data.options.image_size=[64, 32]",
        f"data.test.options={TINY_WORLD}", "rigs.source={preset: nuscenes_front, resize: [64, 32]}",
        "rigs.sweeps=[{pitch: [-4, 4]}]", "experiments=[{kind: source}, {kind: nvs, fractions: [0.5], multi_rig: true}, {kind: oracle, targets: [pitch+4]}]",
        "model.options={stride: 8, depth: [2.0, 18.0, 4.0], channels: 8, bev_channels: 8}",
        "train.max_steps=2", "train.batch_size=2", "trainer.enable_progress_bar=false", "trainer.accelerator=cpu",
        "outputs.plots=false", "outputs.html=false", "outputs.examples=1",
    ]


def test_the_root_is_required_with_one_clear_line():
    recipe = load_recipe(RECIPE)
    from vrkit.runner import stages

    with pytest.raises(ConfigError, match=r"nuscenes_pitch_sweep.yaml: data\.options\.root: expected the path"):
        stages.build_adapter(recipe, "train")


def test_trains_on_nuscenes_format_and_evaluates_in_the_built_in_world(nuscenes_town, tmp_path, one_torch_thread):
    recipe = load_recipe(RECIPE, tiny(nuscenes_town))
    plan = build_plan(recipe)
    adapters = {s.id: s.inputs["adapter"].name for s in plan.of_kind("prepare")}
    assert adapters["prepare/source/train"] == adapters["prepare/source/test_train_data"] == "nuscenes"
    assert adapters["prepare/source/test"] == adapters["prepare/pitch+4/train"] == "procedural"

    out = tmp_path / "out"
    execute(plan, recipe, out, quiet=True)
    res = json.loads((out / "results.json").read_text())
    rigs = {(r["kind"], r["rig"]) for r in res["results"]}
    assert {("source", TRAIN_DATA), ("source", "source"), ("source", "pitch-4"), ("oracle", "pitch+4")} <= rigs
    assert res["domain"]["train_data"].startswith("nuscenes") and res["domain"]["eval_data"].startswith("procedural")
    assert res["domain"]["gap"] is not None
    report = (out / "report.md").read_text()
    assert "## Domain gap" in report and "nuscenes" in report
