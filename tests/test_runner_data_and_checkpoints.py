"""Recipes that evaluate elsewhere than they train (data.test), evaluate a given model
(model.checkpoint), and train oracles on recorded data that serves named target rigs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vrkit.data import BEVGrid
from vrkit.errors import ConfigError, DataError, UnsupportedRigError
from vrkit.recipes import build_plan, load_recipe
from vrkit.recipes.plan import TRAIN_DATA
from vrkit.report.figures import IGNORED_GREY
from vrkit.runner import execute, stage_folders
from vrkit.prepared import load_prepared
from vrkit.runner.stages import MODEL_FILE
from vrkit.testing.boring import BoringBEVModel, BoringDataset
from vrkit.training import load_weights, read_state_dict

from test_runner import make_registry


class NamedViewpoints(BoringDataset):
    """Recorded data of several named viewpoints (like the paper's benchmark folders): each target
    rig is served by name, with the data's own calibration (focal length 2% off the recipe's)."""

    serves_named_rigs = True
    VIEWPOINTS = ("pitch-4", "pitch+4")

    def check_rig(self, rig):
        if rig is None or rig == self.source_rig():
            return self.source_rig()
        if rig.name not in self.VIEWPOINTS:
            raise UnsupportedRigError(f"no viewpoint folder named {rig.name!r}")
        if getattr(rig, "_from_data", False):  # already the data's rig: resolving is idempotent
            return rig
        from vrkit.rig import PinholeModel

        cam = rig.cameras[0]
        K = np.asarray(cam.intrinsics) * np.array([[1.02], [1.02], [1.0]])
        model = PinholeModel(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        served = rig.__class__(rig.name, (cam.__class__(cam.name, cam.width, cam.height, model, cam.sensor_to_ego),),
                               rig.deltas)
        object.__setattr__(served, "_from_data", True)
        return served

    def frames(self, split, rig=None):
        served = self.check_rig(rig)
        frames = super().frames(split, None)
        return frames if served == self.source_rig() else _Relabelled(frames, served)


class _Relabelled:
    def __init__(self, frames, rig):
        self.frames, self.rig = frames, rig

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i].replace(rig=self.rig)


class Recorded(BoringDataset):
    """Recorded data (its own rig only) with other content than the default boring frames."""


class PartlyVisible(BoringDataset):
    """Renderable boring frames whose three cars are 0%, 30% and 100% visible."""

    renders_any_rig = True

    def frame(self, split, index, rig):
        frame = super().frame(split, index, rig)
        b = frame.boxes
        from vrkit.data import Boxes3D

        vis = torch.tensor([0.0, 0.3, 1.0], dtype=torch.float64)[: len(b)]
        return frame.replace(boxes=Boxes3D(b.center, b.size, b.rotation, b.category, b.instance, vis))


class AllVehicles(BoringBEVModel):
    """Predicts a vehicle in every cell (a known answer for the IoU: labelled cells / counted cells)."""

    def forward(self, images, intrinsics, extrinsics):
        out = super().forward(images, intrinsics, extrinsics)
        return 0 * out + 10.0


def registry():
    reg = make_registry()
    reg.register("datasets", "partly_visible", PartlyVisible)
    reg.register("bev_models", "all_vehicles", AllVehicles)
    reg.register("datasets", "viewpoints", NamedViewpoints)
    reg.register("datasets", "seeded", Recorded)
    return reg


BASE = """
name: r
seed: 1
data: {adapter: boring, options: {num_frames: 4}, test_split: val}
rigs:
  source: {preset: nuscenes_front, resize: [64, 32]}
  sweeps: [{pitch: [-4, 4]}]
grid: {x: [0, 16], y: [-8, 8], resolution: 1.0}
model: {name: boring, options: {channels: 4}}
experiments:
  - {kind: source}
  - {kind: source_star}
train: {max_steps: 2, batch_size: 2}
trainer: {enable_progress_bar: false, accelerator: cpu}
outputs: {examples: 1, plots: false}
"""


@pytest.fixture
def recipe_file(tmp_path) -> Path:
    path = tmp_path / "r.yaml"
    path.write_text(BASE)
    return path


def load(path, overrides=()):
    recipe = load_recipe(path, list(overrides), registry=registry())
    return recipe, build_plan(recipe)


def results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


# -- data.test: train on one data set, evaluate on another ----------------------------------------

CROSS = ["data.adapter=seeded", "data.options={num_frames: 4, seed: 3}", "data.test_split=val",
         "data.test={adapter: boring, options: {num_frames: 4}, split: val}",
         "experiments=[{kind: source}, {kind: source_star}, {kind: oracle, targets: [pitch+4]}]"]


def test_cross_domain_plan_takes_test_and_oracle_sets_from_the_evaluation_data(recipe_file):
    recipe, plan = load(recipe_file, CROSS)
    assert recipe.data.cross_domain
    by_id = {s.id: s for s in plan}
    assert by_id["prepare/source/train"].inputs["adapter"].name == "seeded"
    assert by_id["prepare/source/test_train_data"].inputs["adapter"].name == "seeded"
    for sid in ("prepare/source/test", "prepare/pitch+4/test", "prepare/pitch+4/train"):
        assert by_id[sid].inputs["adapter"].name == "boring", sid
    assert by_id["prepare/pitch+4/train"].inputs["split"] == "train"
    assert f"evaluate/source/{TRAIN_DATA}" in by_id


def test_cross_domain_run_reports_the_domain_gap(recipe_file, tmp_path):
    out = tmp_path / "out"
    recipe, plan = load(recipe_file, CROSS)
    execute(plan, recipe, out, quiet=True)
    res = results(out)
    iou = {(r["kind"], r["rig"]): r["iou"] for r in res["results"]}
    gap = res["domain"]
    assert gap["source_iou_train_data"] == pytest.approx(iou[("source", TRAIN_DATA)])
    assert gap["source_iou_eval_data"] == pytest.approx(iou[("source", "source")])
    assert gap["gap"] == pytest.approx(iou[("source", TRAIN_DATA)] - iou[("source", "source")])
    report = (out / "report.md").read_text()
    assert "## Domain gap" in report and "seeded" in report and TRAIN_DATA in report
    # The two test sets really are different data: seed 3 of the recorded set, seed 0 of the other.
    folders = stage_folders(plan, out)
    own = load_prepared(folders["prepare/source/test_train_data"])["images"]
    other = load_prepared(folders["prepare/source/test"])["images"]
    assert own.shape == other.shape and not torch.equal(own, other)


def test_without_data_test_nothing_changes(recipe_file):
    recipe, plan = load(recipe_file)
    assert not recipe.data.cross_domain
    assert not any("train_data" in s.id for s in plan)


def test_data_test_is_validated_like_data(recipe_file):
    with pytest.raises(ConfigError, match=r"data\.test\.adapter.*unknown datasets plugin"):
        load(recipe_file, ["data.test={adapter: nope}"])
    with pytest.raises(ConfigError, match=r"data\.test\.options\.bogus"):
        load(recipe_file, ["data.test={adapter: boring, options: {bogus: 1}}"])


def test_oracle_needs_evaluation_data_that_serves_the_targets(recipe_file):
    with pytest.raises(ConfigError, match="oracle needs training frames of each target rig"):
        load(recipe_file, ["data.adapter=recorded", "experiments=[{kind: oracle}]"])
    # Recorded training data is fine when the evaluation data renders the targets.
    load(recipe_file, [*CROSS[:4], "experiments=[{kind: oracle}]"])


# -- oracles and exact calibrations on recorded data with named viewpoints ------------------------


def test_recorded_viewpoints_serve_oracles_with_the_data_calibration(recipe_file, tmp_path):
    out = tmp_path / "out"
    recipe, plan = load(recipe_file, ["data.adapter=viewpoints", "data.options={num_frames: 4}",
                                      "experiments=[{kind: source}, {kind: oracle}]"])
    execute(plan, recipe, out, quiet=True)
    folders = stage_folders(plan, out)
    K_data = load_prepared(folders["prepare/pitch+4/train"])["intrinsics"][0, 0]
    K_recipe = torch.as_tensor(recipe.rig("pitch+4").cameras[0].intrinsics)
    assert K_data[0, 0] == pytest.approx(1.02 * float(K_recipe[0, 0]))  # the data's, not the recipe's
    rows = results(out)["results"]
    assert {(r["kind"], r["rig"]) for r in rows} >= {("oracle", "pitch-4"), ("oracle", "pitch+4")}


def test_a_named_target_the_data_lacks_is_one_clear_error(recipe_file, tmp_path):
    recipe, plan = load(recipe_file, ["data.adapter=viewpoints", "rigs.sweeps=[{pitch: [-2]}]",
                                      "experiments=[{kind: oracle}]"])
    with pytest.raises(UnsupportedRigError) as err:
        execute(plan, recipe, tmp_path / "out", quiet=True)
    assert "\n" not in str(err.value) and "pitch-2" in str(err.value)


# -- model.checkpoint --------------------------------------------------------------------------


def _trained(recipe_file, tmp_path) -> tuple[Path, dict]:
    out = tmp_path / "trained"
    recipe, plan = load(recipe_file)
    execute(plan, recipe, out, quiet=True)
    rows = {(r["kind"], r["rig"]): r["iou"] for r in results(out)["results"]}
    return stage_folders(plan, out)["train/source"] / MODEL_FILE, rows


def test_a_checkpoint_is_evaluated_as_it_is_without_training_data(recipe_file, tmp_path):
    ckpt, trained = _trained(recipe_file, tmp_path)
    out = tmp_path / "eval"
    recipe, plan = load(recipe_file, [f"model.checkpoint={ckpt}", "train.max_steps=0"])
    assert "prepare/source/train" not in plan and plan["train/source"].deps == ()
    execute(plan, recipe, out, quiet=True)
    again = {(r["kind"], r["rig"]): r["iou"] for r in results(out)["results"]}
    assert again == pytest.approx(trained)  # the same weights give the same numbers


def test_the_checkpoint_content_is_part_of_the_key(recipe_file, tmp_path):
    ckpt, _ = _trained(recipe_file, tmp_path)
    copy = tmp_path / "copy.pt"
    copy.write_bytes(ckpt.read_bytes())
    _, a = load(recipe_file, [f"model.checkpoint={ckpt}", "train.max_steps=0"])
    _, b = load(recipe_file, [f"model.checkpoint={copy}", "train.max_steps=0"])
    assert a["train/source"].key == b["train/source"].key  # moved, same bytes: same model
    blob = torch.load(copy, weights_only=True)
    blob["state_dict"] = {k: v + 1 for k, v in blob["state_dict"].items()}
    torch.save(blob, copy)
    _, c = load(recipe_file, [f"model.checkpoint={copy}", "train.max_steps=0"])
    assert c["train/source"].key != a["train/source"].key


def test_checkpoint_paths_in_a_file_are_relative_to_it(recipe_file, tmp_path):
    ckpt, _ = _trained(recipe_file, tmp_path)
    (tmp_path / "weights").mkdir()
    (tmp_path / "weights" / "m.pt").write_bytes(ckpt.read_bytes())
    text = BASE.replace("model: {name: boring, options: {channels: 4}}",
                        "model: {name: boring, options: {channels: 4}, checkpoint: weights/m.pt}")
    path = tmp_path / "with_ckpt.yaml"
    path.write_text(text)
    recipe, _ = load(path, ["train.max_steps=0"])
    assert recipe.checkpoint.path == (tmp_path / "weights" / "m.pt").resolve()


def test_checkpoint_errors_are_one_line(recipe_file, tmp_path):
    with pytest.raises(ConfigError, match=r"model\.checkpoint: cannot read"):
        load(recipe_file, [f"model.checkpoint={tmp_path / 'missing.pt'}"])
    with pytest.raises(ConfigError, match=r"train\.max_steps: 0 steps trains nothing"):
        load(recipe_file, ["train.max_steps=0"])
    ckpt, _ = _trained(recipe_file, tmp_path)
    with pytest.raises(ConfigError, match="0 steps evaluates model.checkpoint, but every experiment must train"):
        load(recipe_file, [f"model.checkpoint={ckpt}", "train.max_steps=0", "experiments=[{kind: extrinsic_aug}]"])
    with pytest.raises(ConfigError, match=r"experiments\[1\]\.train\.max_steps: .*must train to differ"):
        load(recipe_file, [f"model.checkpoint={ckpt}", "experiments=[{kind: source}, {kind: extrinsic_aug, train: {max_steps: 0}}]"])
    # Evaluation only: the experiments that must train and give no steps of their own are left out.
    recipe, plan = load(recipe_file, [f"model.checkpoint={ckpt}", "train.max_steps=0", "experiments=[{kind: source}, {kind: extrinsic_aug}]"])
    assert recipe.skipped == ("extrinsic_aug",) and [e.kind for e in recipe.experiments] == ["source"]
    # Weights of a model built with other options: refused when the stage runs, naming the file.
    recipe, plan = load(recipe_file, [f"model.checkpoint={ckpt}", "train.max_steps=0", "model.options={channels: 8}"])
    with pytest.raises(DataError) as err:
        execute(plan, recipe, tmp_path / "bad", quiet=True)
    assert str(ckpt) in str(err.value) and "\n" not in str(err.value)


def _touch(path):
    Path(path).write_text("pwned")


class _RunsCode:
    """Pickles as a call of _touch: what torch.load(weights_only=False) would execute."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (_touch, (str(self.marker),))


def test_the_checkpoint_is_opened_and_checked_at_plan_time(recipe_file, tmp_path, monkeypatch):
    state = BoringBEVModel(BEVGrid(x=(0.0, 16.0), y=(-8.0, 8.0), resolution=1.0), channels=4).state_dict()
    torch.save(state, tmp_path / "plain.pt")
    torch.save({"state_dict": {f"model.{k}": v for k, v in state.items()}, "epoch": 3}, tmp_path / "lightning.ckpt")
    loads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **kw: loads.append(kw) or real_load(*a, **kw))
    for name in ("plain.pt", "lightning.ckpt"):
        recipe, _ = load(recipe_file, [f"model.checkpoint={tmp_path / name}", "train.max_steps=0"])
        assert recipe.checkpoint.path == tmp_path / name
    assert [(kw["weights_only"], kw["mmap"]) for kw in loads] == [(True, True)] * 2  # mapped, not read a second time

    (tmp_path / "folder.pt").mkdir()
    (tmp_path / "notes.pt").write_text("these are not weights\n")
    whole = (tmp_path / "plain.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(whole[: len(whole) // 2])
    marker = tmp_path / "pwned"
    torch.save({"weight": torch.zeros(2), "extra": _RunsCode(marker)}, tmp_path / "unsafe.pt")
    refusals = {
        "folder.pt": r"is a folder; expected a weights file",
        "missing.pt": r"cannot read .*missing\.pt.*No such file",
        "notes.pt": r"notes\.pt: not a torch weights file; expected a file written by torch\.save",
        "cut.pt": r"cut\.pt: not a torch weights file \(PytorchStreamReader failed reading zip archive",
        "unsafe.pt": r"unsafe\.pt: unsafe checkpoint: loading it would run code \(it pickles [\w.]*_touch\)",
    }
    for name, message in refusals.items():
        with pytest.raises(ConfigError, match=rf"^--set: model\.checkpoint: .*{message}") as err:
            load(recipe_file, [f"model.checkpoint={tmp_path / name}"])
        assert "\n" not in str(err.value), name
    assert not marker.exists()  # refused, never executed
    if Path("/dev/zero").exists():  # hashing a device would never end
        with pytest.raises(ConfigError, match=r"model\.checkpoint: '/dev/zero' is not a regular file"):
            load(recipe_file, ["model.checkpoint=/dev/zero"])


def test_load_weights_reads_vrkit_lightning_and_plain_formats(tmp_path):
    grid = BEVGrid(x=(0.0, 8.0), y=(-4.0, 4.0), resolution=1.0)
    torch.manual_seed(0)
    trained = BoringBEVModel(grid, channels=4)
    state = trained.state_dict()
    files = {
        "vrkit.pt": {"state_dict": state, "vrkit_model": {"name": "boring"}},
        "lightning.ckpt": {"state_dict": {f"model.{k}": v for k, v in state.items()}, "epoch": 3},
        "plain.pt": state,
    }
    for name, blob in files.items():
        torch.save(blob, tmp_path / name)
        torch.manual_seed(1)
        fresh = BoringBEVModel(grid, channels=4)
        load_weights(fresh, tmp_path / name, expected="boring")
        for k, v in fresh.state_dict().items():
            assert torch.equal(v, state[k]), (name, k)
    with pytest.raises(DataError, match="weights of model 'boring', but the recipe's model is 'lss'"):
        load_weights(BoringBEVModel(grid, channels=4), tmp_path / "vrkit.pt", expected="lss")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="not a torch weights file"):
        read_state_dict(tmp_path / "junk.pt")


# -- grid.min_visibility -----------------------------------------------------------------------


@pytest.mark.parametrize("threshold", [0.0, 0.1, 0.5])
def test_the_visibility_filter_leaves_unseen_objects_out_of_the_iou(recipe_file, tmp_path, threshold):
    out = tmp_path / "out"
    recipe, plan = load(recipe_file, ["data.adapter=partly_visible", "model.name=all_vehicles",
                                      f"grid.min_visibility={threshold}", "experiments=[{kind: source}]",
                                      "rigs.sweeps=[]"])
    assert plan["train/source"].inputs["min_visibility"] == threshold
    execute(plan, recipe, out, quiet=True)
    data = load_prepared(stage_folders(plan, out)["prepare/source/test"])
    bev, vis = data["bev"].bool(), data["visibility"].float()
    ignored = bev & (vis < threshold)
    expected = float((bev & ~ignored).sum()) / float(bev.numel() - ignored.sum())
    iou = results(out)["results"][0]["iou"]
    assert iou == pytest.approx(expected, rel=1e-5)
    if threshold == 0.5:  # both less visible cars are out: a different number than without the filter
        assert float(ignored.sum()) > 0 and iou != pytest.approx(float(bev.sum()) / bev.numel())
    # The report's example pictures grey exactly the cells left out.
    picture = cv2.imread(str(out / "examples" / "bev_source.png"))[..., ::-1]
    assert bool((picture == IGNORED_GREY).all(-1).any()) == bool(ignored.any())


def test_the_grid_is_part_of_the_prepared_data_key(recipe_file):
    _, a = load(recipe_file)
    _, b = load(recipe_file, ["grid.resolution=0.5"])
    assert a["prepare/source/train"].key != b["prepare/source/train"].key  # labels are rasterised on the grid


def test_train_flip_mirrors_stored_samples_on_a_symmetric_grid(recipe_file, tmp_path):
    from vrkit.runner import stages
    from vrkit.prepared import PreparedSamples
    from vrkit.training import BEVFrameDataset

    out = tmp_path / "out"
    recipe, plan = load(recipe_file, ["train.flip=true", "experiments=[{kind: source}]", "rigs.sweeps=[]"])
    execute(plan.select("prepare/*"), recipe, out, quiet=True)
    data = load_prepared(stage_folders(plan, out)["prepare/source/train"])
    ctx = stages.StageContext(recipe, plan["train/source"], {}, tmp_path)
    fast = stages._datasets(ctx, recipe.train, [(data, None)], None)
    assert isinstance(fast, PreparedSamples) and fast.flip == 0.5
    torch.manual_seed(0)
    flipped = sum(not torch.equal(fast[0]["images"], data["images"][0].float() / 255) for _ in range(40))
    assert 8 < flipped < 32  # about half
    recipe2, _ = load(recipe_file, ["train.flip=true", "grid.y=[-6, 8]"])  # asymmetric: re-rasterised instead
    ctx2 = stages.StageContext(recipe2, plan["train/source"], {}, tmp_path)
    assert isinstance(stages._datasets(ctx2, recipe2.train, [(data, None)], None), BEVFrameDataset)
