"""The shipped experiment recipes validate against the installed plugins and plan the paper's experiments."""

from __future__ import annotations

from pathlib import Path

import pytest

from vrkit.errors import PluginError
from vrkit.recipes import build_plan, load_recipe

REPO = Path(__file__).resolve().parents[1]
CPU = ["pitch_sweep", "yaw_sweep", "height_sweep", "pitch_height_sweep", "paper_table1", "smoke"]
GPU = ["pitch_sweep", "yaw_sweep", "height_sweep", "pitch_height_sweep", "paper_table1"]


@pytest.fixture(scope="module", autouse=True)
def _plugins():
    from vrkit.registry import default_registry

    reg = default_registry()
    try:
        for kind, name in (("datasets", "procedural"), ("bev_models", "lss"), ("synthesizers", "homography")):
            reg.get(kind, name)
    except PluginError as err:
        pytest.skip(f"first-party plugins not importable: {err}")


@pytest.mark.parametrize("name", CPU)
def test_cpu_recipes_validate_and_plan(name):
    recipe = load_recipe(REPO / "recipes" / f"{name}.yaml")
    plan = build_plan(recipe)
    assert plan.counts()["report"] == 1 and plan.counts()["evaluate"] >= 3
    kinds = {e.kind for e in recipe.experiments}
    assert {"source", "source_star", "oracle"} <= kinds


@pytest.mark.parametrize("name", GPU)
def test_paper_scale_recipes_validate(name):
    recipe = load_recipe(REPO / "recipes" / "paper" / f"{name}.yaml")
    assert recipe.trainer["accelerator"] == "gpu" and recipe.train.max_steps >= 10000
    assert build_plan(recipe).counts()["train"] >= 3


def test_paper_table1_has_the_six_targets_and_every_experiment():
    recipe = load_recipe(REPO / "recipes" / "paper_table1.yaml")
    assert recipe.target_names == ("pitch-10", "pitch-5", "pitch+5", "depth+1.50", "height+0.20", "height+0.80")
    assert {e.kind for e in recipe.experiments} == {"source", "source_star", "extrinsic_aug", "nvs", "oracle"}
    assert any(e.multi_rig for e in recipe.experiments)
    assert recipe.experiment("nvs_worldsheet").targets == recipe.target_names  # the paper's method on all six
    assert recipe.data.options["lidar"] is True  # its lidar supervision
    gpu = load_recipe(REPO / "recipes" / "paper" / "paper_table1.yaml")
    assert gpu.experiment("nvs_homography").fractions == (0.25, 0.5, 1.0)
    assert gpu.experiment("nvs_worldsheet").fractions == (0.25, 0.5, 1.0)
