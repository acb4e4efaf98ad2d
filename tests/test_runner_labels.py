"""The adapter's label definition is what the runner trains and scores on, and what keys prepared labels:
nuScenes' ``bev: lss`` / ``bev: cvt`` and vrbench's ``bev: released``."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vrkit.data import Boxes3D, LabelDefinition
from vrkit.errors import ConfigError
from vrkit.recipes import build_plan, load_recipe
from vrkit.registry import Registry
from vrkit.runner import execute, stage_folders
from vrkit.prepared import PreparedFrames, load_prepared, pack_frames, prepared_labels
from vrkit.testing.boring import BoringBEVModel, BoringDataset
from vrkit.training import BEVFrameDataset
from vrkit_nuscenes import NuScenesAdapter, export_nuscenes
from vrkit_vrbench import VRBenchAdapter, released_bev
from vrkit_vrbench.example import write_carla_tree

# A car, a police car, a bus seen 20-40 % (nuScenes visibility token 1) and a pedestrian, apart.
CATEGORIES = ("vehicle.car", "vehicle.emergency.police", "vehicle.bus.rigid", "human.pedestrian.adult")
CENTRES = [[8.0, -5.0, 0.8], [8.0, 5.0, 0.8], [17.0, 0.0, 1.5], [14.0, -9.0, 0.9]]
SIZES = [[4.5, 1.9, 1.6], [4.8, 2.0, 1.6], [10.0, 2.6, 3.0], [0.8, 0.8, 1.8]]
VISIBILITY = (0.95, 0.9, 0.3, 0.5)

RECIPE = """
name: labels
data: {adapter: nuscenes, options: {version: v1.0-vrkit, ego_frame: camera, lidar: false}, test_split: val}
rigs: {source: {preset: nuscenes_front, resize: [64, 32]}}
grid: {x: [0, 24], y: [-12, 12], resolution: 1.0}
model: {name: boring, options: {channels: 4}}
experiments: [{kind: source}]
train: {max_steps: 1, batch_size: 2}
trainer: {enable_progress_bar: false, accelerator: cpu}
outputs: {examples: 0, plots: false}
"""


def registry() -> Registry:
    reg = Registry([], disabled=())
    reg.register("datasets", "nuscenes", NuScenesAdapter)
    reg.register("datasets", "vrbench", VRBenchAdapter)
    reg.register("bev_models", "boring", BoringBEVModel)
    return reg


@pytest.fixture(scope="module")
def nuscenes_root(tmp_path_factory) -> Path:
    data = BoringDataset(num_frames=2, width=64, height=32, cars=4)
    boxes = Boxes3D.from_yaw(CENTRES, SIZES, [0.0, 0.2, 0.0, 0.0], list(CATEGORIES),
                             visibility=torch.tensor(VISIBILITY, dtype=torch.float64))
    frames = {s: [f.replace(boxes=boxes) for f in data.frames(s)] for s in data.splits()}
    return export_nuscenes(frames, tmp_path_factory.mktemp("nusc") / "export", image_format="png")


@pytest.fixture
def recipe_file(tmp_path) -> Path:
    path = tmp_path / "labels.yaml"
    path.write_text(RECIPE)
    return path


def plan_of(recipe_file, overrides):
    recipe = load_recipe(recipe_file, list(overrides), registry=registry())
    return recipe, build_plan(recipe)


def prepared(recipe_file, overrides, out) -> dict:
    """The source training set as the runner prepares it (only that stage runs)."""
    recipe, plan = plan_of(recipe_file, overrides)
    execute(plan.select("prepare/source/train"), recipe, out, quiet=True)
    return load_prepared(stage_folders(plan, out)["prepare/source/train"])


def test_lss_and_cvt_give_different_training_labels(nuscenes_root, recipe_file, tmp_path):
    root = f"data.options.root={nuscenes_root}"
    lss = prepared(recipe_file, [root, "data.options.bev=lss"], tmp_path / "out")
    cvt = prepared(recipe_file, [root, "data.options.bev=cvt"], tmp_path / "out")  # one run folder, two label sets
    grid = load_recipe(recipe_file, [root], registry=registry()).grid
    for k, frame in enumerate(NuScenesAdapter(nuscenes_root, version="v1.0-vrkit", ego_frame="camera", lidar=False).frames("train")):
        assert frame.boxes.category == CATEGORIES
        vehicles = [True, True, True, False]  # the pedestrian has no channel on the recipe's grid
        everything = grid.rasterize(frame.boxes.select(vehicles))
        only_car = grid.rasterize(frame.boxes.select([True, False, False, False]))
        # LSS: every vehicle.*; CVT: no emergency vehicle and nothing under 40 % visible.
        assert torch.equal(lss["bev"][k].float(), everything)
        assert torch.equal(cvt["bev"][k].float(), only_car)
        assert int(cvt["bev"][k].sum()) < int(lss["bev"][k].sum())
        # Cells the definition leaves out carry no visibility either.
        assert float(cvt["visibility"][k][everything.bool() & ~only_car.bool()].abs().sum()) == 0.0
    assert prepared_labels(lss).name == "lss" and prepared_labels(cvt).name == "cvt"
    # Augmented or resized training samples re-rasterise the stored boxes: with the same definition.
    for data in (lss, cvt):
        samples = BEVFrameDataset(PreparedFrames(data), grid, labels=prepared_labels(data))
        assert all(torch.equal(samples[k]["bev"], data["bev"][k].float()) for k in range(len(samples)))


def test_the_label_definition_keys_prepared_labels(nuscenes_root, recipe_file, monkeypatch):
    root = f"data.options.root={nuscenes_root}"
    _, lss = plan_of(recipe_file, [root, "data.options.bev=lss"])
    _, cvt = plan_of(recipe_file, [root, "data.options.bev=cvt"])
    for stage in ("prepare/source/train", "prepare/source/test"):
        assert lss[stage].key != cvt[stage].key
        assert lss[stage].inputs["labels"].name == "lss" and cvt[stage].inputs["labels"].name == "cvt"
    assert lss["train/source"].key != cvt["train/source"].key  # and everything downstream
    # Keyed by what the definition says, not only by the option that names it.
    wider = LabelDefinition("cvt", scope=("vehicle.*",), keep=("vehicle.*",), min_visibility=0.4)
    monkeypatch.setattr(NuScenesAdapter, "label_definition", classmethod(lambda cls, options: wider))
    _, changed = plan_of(recipe_file, [root, "data.options.bev=cvt"])
    assert changed["prepare/source/train"].key != cvt["prepare/source/train"].key


def test_an_unknown_definition_is_one_line_naming_the_recipe_field(nuscenes_root, recipe_file):
    with pytest.raises(ConfigError) as err:
        plan_of(recipe_file, [f"data.options.root={nuscenes_root}", "data.options.bev=mine"])
    text = str(err.value)
    # Refused while the recipe loads, naming where the value came from.
    assert "\n" not in text and text.startswith("--set: data.options.bev: ") and "unknown vehicle definition 'mine'" in text


# -- vrbench: the released label masks -----------------------------------------------------------

VRBENCH = ["data.adapter=vrbench", "data.options={layout: carla}", "data.test_split=test",
           "rigs.source={preset: nuscenes_front, resize: [32, 24], name: pitch0}",
           "grid={x: [-50, 50], y: [-50, 50], resolution: 0.5}"]


@pytest.fixture(scope="module")
def carla_root(tmp_path_factory) -> Path:
    return write_carla_tree(tmp_path_factory.mktemp("carla") / "carla", viewpoints=("pitch0",), frames=2)


def test_vrbench_trains_and_scores_on_the_released_masks_when_asked(carla_root, recipe_file, tmp_path):
    root = f"data.options.root={carla_root}"
    ours = prepared(recipe_file, [*VRBENCH, root], tmp_path / "out")
    released = prepared(recipe_file, [*VRBENCH, root, "data.options.bev=released"], tmp_path / "out")
    grid = load_recipe(recipe_file, [*VRBENCH, root], registry=registry()).grid
    frames = VRBenchAdapter(root=carla_root).frames("train")
    assert len(frames) == len(released["bev"]) == 2
    for k, frame in enumerate(frames):
        assert torch.equal(ours["bev"][k].float(), grid.rasterize(frame.boxes))
        assert torch.equal(released["bev"][k].float(), released_bev(frame.boxes, grid))
        assert not torch.equal(released["bev"][k], ours["bev"][k])
        # Every released cell has the visibility of its box (1 in CARLA), so a filter keeps it.
        assert torch.equal(released["visibility"][k] > 0, released["bev"][k].bool())
    _, a = plan_of(recipe_file, [*VRBENCH, root])
    _, b = plan_of(recipe_file, [*VRBENCH, root, "data.options.bev=released"])
    assert a["prepare/source/test"].key != b["prepare/source/test"].key
    with pytest.raises(ConfigError, match=r"data\.options\.bev: .*unknown value 'paper'; expected one of vrkit, released"):
        plan_of(recipe_file, [*VRBENCH, root, "data.options.bev=paper"])


def test_vertex_fill_keeps_the_largest_visibility_and_the_grid_channels():
    from vrkit.data import BEVGrid

    grid = BEVGrid(x=(0.0, 10.0), y=(-5.0, 5.0), resolution=1.0, classes={"car": ["vehicle.car"], "truck": ["vehicle.truck"]})
    boxes = Boxes3D.from_yaw([[4.0, 0.0, 0.8], [5.0, 0.0, 0.8], [8.0, 3.0, 1.0]], [[4.0, 2.0, 1.6]] * 3, [0.0] * 3,
                             ["vehicle.car", "vehicle.car", "vehicle.truck"],
                             visibility=torch.tensor([0.2, 0.7, 0.5], dtype=torch.float64))
    labels, vis = LabelDefinition(fill="vertices").labels_and_visibility(grid, boxes)
    assert torch.equal(labels, released_bev(boxes, grid))
    # Cell (5, 5) lies in both cars: the more visible one wins; the truck is alone in its channel.
    assert float(vis[0, 5, 5]) == pytest.approx(0.7) and float(vis[0, 2, 5]) == pytest.approx(0.2)
    assert float(vis[1, 8, 8]) == pytest.approx(0.5) and float(vis[1, 5, 5]) == 0.0
    # Off the grid, nothing; a definition round-trips through the prepared file's JSON.
    far = Boxes3D.from_yaw([[40.0, 0.0, 0.8]], [[4.0, 2.0, 1.6]], [0.0], ["vehicle.car"])
    assert not LabelDefinition(fill="vertices").labels(grid, far).any()
    data = pack_frames([BoringDataset(num_frames=1).frames("train")[0]], grid, labels=LabelDefinition(fill="vertices"))
    assert prepared_labels(data) == LabelDefinition(fill="vertices")
    with pytest.raises(ConfigError, match="unknown fill 'edges'; expected one of centres, vertices"):
        LabelDefinition(fill="edges")
