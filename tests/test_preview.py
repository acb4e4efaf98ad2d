"""The preview experiment: a model's IoU on a target rig predicted from source-rig data alone.

The known answer: a synthesizer that returns the true target view (the built-in world renders
any rig) makes the prediction equal to the measured IoU, on all cells and on covered cells.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError
from vrkit.interfaces import ViewSynthesizer
from vrkit.recipes import build_plan, load_recipe
from vrkit.registry import Registry
from vrkit.report.preview import kendall_tau, summarize_previews
from vrkit.runner import execute, stage_folders
from vrkit.runner.stages import covered_cells
from vrkit.testing.boring import BoringBEVModel, BoringDataset, BoringSynthesizer


class RenderableBoring(BoringDataset):
    renders_any_rig = True


class TrueView(ViewSynthesizer):
    """The known answer: the built-in world's own render of the frame from the target rig.

    Tokens do not depend on the rig, so the frame of the target rig with the source frame's token
    is the same moment seen by the target cameras."""

    def __init__(self, world: dict | None = None, split: str = "test"):
        from vrkit_procedural import ProceduralWorld

        self.world, self.split, self._by_rig = ProceduralWorld(**(world or {})), split, {}

    def synthesize_frame(self, frame, target):
        key = json.dumps(target.to_dict(), sort_keys=True)
        if key not in self._by_rig:
            frames = self.world.frames(self.split, target)
            self._by_rig[key] = (frames, {frames[i].token: i for i in range(len(frames))})
        frames, index = self._by_rig[key]
        out = frames[index[frame.token]]
        return out.replace(valid=torch.ones_like(out.images[:, :1], dtype=torch.bool))


def registry(procedural: bool = False) -> Registry:
    reg = Registry([], disabled=())
    reg.register("datasets", "boring", RenderableBoring)
    reg.register("datasets", "recorded", BoringDataset)
    reg.register("bev_models", "boring", BoringBEVModel)
    reg.register("synthesizers", "boring", BoringSynthesizer)
    reg.register("synthesizers", "true_view", TrueView)
    if procedural:
        from vrkit_homography import HomographySynthesizer
        from vrkit_procedural import ProceduralWorld

        reg.register("datasets", "procedural", ProceduralWorld)
        reg.register("synthesizers", "homography", HomographySynthesizer)
    return reg


BORING = """
name: p
data: {adapter: boring, options: {num_frames: 4}, test_split: val}
rigs:
  source: {preset: nuscenes_front, resize: [64, 32]}
  sweeps: [{pitch: [-4, 4]}]
grid: {x: [0, 16], y: [-8, 8], resolution: 1.0}
model: {name: boring, options: {channels: 4}}
synthesizers:
  boring: {name: boring}
experiments:
  - {kind: source}
  - {kind: preview}
train: {max_steps: 2, batch_size: 2}
trainer: {enable_progress_bar: false, accelerator: cpu}
outputs: {examples: 1, plots: true, html: true}
"""


def write(tmp_path: Path, text: str, name: str = "p.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def load(path, overrides=(), reg=None):
    recipe = load_recipe(path, list(overrides), registry=reg or registry())
    return recipe, build_plan(recipe)


def test_plan_reuses_the_source_models_evaluations(tmp_path):
    recipe, plan = load(write(tmp_path, BORING))
    exp = recipe.experiment("preview_boring")
    assert exp.model_of == "source" and exp.measure is True and exp.synthesizer == "boring"
    previews = [s for s in plan.of_kind("evaluate") if s.info["kind"] == "preview"]
    assert [s.id for s in previews] == ["evaluate/preview_boring/pitch-4", "evaluate/preview_boring/pitch+4"]
    for s in previews:
        assert s.deps[0] == "train/source" and s.deps[1].startswith("transform/boring/")
        assert s.info["measured"] == f"evaluate/source/{s.info['rig']}" and s.info["source_eval"] == "evaluate/source/source"
    # The preview's transforms re-render the source *test* split, every frame.
    for t in plan.of_kind("transform"):
        assert t.deps == ("prepare/source/test",) and t.id.endswith("/preview")
    assert len(plan.of_kind("train")) == 1


def test_preview_runs_and_the_report_says_which_score_is_which(tmp_path):
    recipe, plan = load(write(tmp_path, BORING))
    out = tmp_path / "out"
    execute(plan, recipe, out, quiet=True)
    data = json.loads((out / "results.json").read_text())
    rows = data["preview"]["rows"]
    assert {r["rig"] for r in rows} == {"pitch-4", "pitch+4"}
    for r in rows:
        assert 0 <= r["predicted"] <= 1 and 0 <= r["predicted_covered"] <= 1 and r["measured"] is not None
        assert math.isclose(r["error"], r["predicted"] - r["measured"])
        assert 0 < r["covered_cells"] <= 1
    # The boring synthesizer leaves a strip empty after a pitch: fewer cells covered than all.
    assert min(r["covered_cells"] for r in rows) < 1
    md = (out / "report.md").read_text()
    assert "## Preview: predicted against measured IoU" in md
    assert "predicted (all cells)" in md and "predicted (covered cells)" in md and "Kendall's tau" in md
    assert (out / "plots" / "preview_vs_pitch.png").is_file()
    # The main table has the measured source model, not the predictions.
    assert {r["method"] for r in data["results"]} == {"source"}
    metrics = json.loads((stage_folders(plan, out)["evaluate/preview_boring/pitch+4"] / "metrics.json").read_text())
    assert metrics["scoring"]["iou"] == "all cells" and "covered" in metrics["scoring"]["iou_covered"]


class BlackPixelSpy(BoringBEVModel):
    """Records, per forward pass, the share of pixels that are black in every channel."""

    seen: list[float] = []

    def forward(self, images, intrinsics, extrinsics):
        BlackPixelSpy.seen.append(float((images == 0).all(dim=2).float().mean()))
        return super().forward(images, intrinsics, extrinsics)


@pytest.mark.parametrize("holes", ["nearest", "black"])
def test_the_model_sees_the_holes_as_the_preview_says(tmp_path, holes):
    reg = registry()
    reg.register("bev_models", "spy", BlackPixelSpy)
    text = BORING.replace("name: boring, options", "name: spy, options").replace(
        "  - {kind: preview}", f"  - {{kind: preview, holes: {holes}}}")
    recipe, plan = load(write(tmp_path, text), reg=reg)
    previews = [s for s in plan.of_kind("evaluate") if s.info["kind"] == "preview"]
    assert all(s.inputs["holes"] == holes for s in previews)
    out = tmp_path / "out"
    BlackPixelSpy.seen = []
    execute(plan, recipe, out, quiet=True)
    # The boring synthesizer leaves a strip black after a pitch; its source frames have no black pixel.
    if holes == "black":
        assert max(BlackPixelSpy.seen) > 0.02
    else:
        assert max(BlackPixelSpy.seen) == 0.0
    rows = json.loads((out / "results.json").read_text())["preview"]["rows"]
    assert {r["holes"] for r in rows} == {holes}
    said = "filled from their nearest shown pixel" if holes == "nearest" else "black, as synthesized"
    assert f"The model sees the holes {said}." in (out / "report.md").read_text()


def test_previews_that_differ_in_holes_share_the_synthesized_frames(tmp_path):
    text = BORING.replace("  - {kind: preview}", "  - {kind: preview}\n  - {kind: preview, name: dark, holes: black}")
    recipe, plan = load(write(tmp_path, text))
    a, b = plan["evaluate/preview_boring/pitch+4"], plan["evaluate/dark/pitch+4"]
    assert a.deps == b.deps and a.key != b.key
    with pytest.raises(ConfigError, match="unknown value 'blur'"):
        load(write(tmp_path, BORING.replace("  - {kind: preview}", "  - {kind: preview, holes: blur}")))


def test_a_preview_only_recipe_on_recorded_data_reads_no_target_rig_data(tmp_path):
    text = BORING.replace("adapter: boring", "adapter: recorded").replace("  - {kind: source}\n", "")
    recipe, plan = load(write(tmp_path, text))
    exp = recipe.experiment("preview_boring")
    assert exp.model_of is None and exp.measure is False
    prepares = [s.id for s in plan.of_kind("prepare")]
    assert prepares == ["prepare/source/train", "prepare/source/test"]
    out = tmp_path / "out"
    execute(plan, recipe, out, quiet=True)
    rows = json.loads((out / "results.json").read_text())["preview"]["rows"]
    assert len(rows) == 2 and all(r["measured"] is None and r["error"] is None for r in rows)
    assert all(r["source_iou"] is not None and r["predicted_change"] is not None for r in rows)
    assert "predicted change" in (out / "report.md").read_text()


@pytest.mark.parametrize("change, message", [
    ("  - {kind: preview, measure: true}", "serves only its recorded rig"),
    ("  - {kind: preview, model_of: nope}", "unknown experiment 'nope'"),
    ("  - {kind: preview, model_of: oracle}\n  - {kind: oracle}", "a oracle experiment"),
])
def test_bad_previews_are_one_line_naming_the_key(tmp_path, change, message):
    text = BORING.replace("  - {kind: preview}", change)
    if "measure: true" in change:
        text = text.replace("adapter: boring", "adapter: recorded")
    with pytest.raises(ConfigError) as err:
        load(write(tmp_path, text))
    assert message in str(err.value) and "experiments[1]" in str(err.value) and "\n" not in str(err.value)


def test_model_of_an_nvs_experiment_needs_one_fraction(tmp_path):
    text = BORING.replace("  - {kind: preview}", "  - {kind: nvs, fractions: [0.5, 1.0]}\n  - {kind: preview, model_of: nvs_boring}")
    with pytest.raises(ConfigError, match="2 fractions"):
        load(write(tmp_path, text))
    recipe, plan = load(write(tmp_path, text.replace("[0.5, 1.0]", "[0.5]")))
    s = plan["evaluate/preview_boring_nvs_boring/pitch+4"]
    assert s.deps[0] == "train/nvs_boring/pitch+4/0.5"  # the model fine-tuned for that target
    assert s.info["measured"] == "evaluate/nvs_boring/pitch+4/0.5"


def test_covered_cells_marks_cells_whose_column_falls_in_a_hole():
    grid = BEVGrid(x=(0.0, 20.0), y=(-10.0, 10.0), resolution=1.0, classes={"v": ["vehicle.*"]})
    from vrkit.testing.boring import boring_rig

    rig = boring_rig(width=64, height=32)
    K = torch.as_tensor(rig.intrinsics_tensor(torch.float64))[None]
    E = torch.as_tensor(rig.extrinsics_tensor(torch.float64))[None]
    full = torch.ones(1, 1, 1, 32, 64, dtype=torch.bool)
    assert covered_cells(full, K, E, grid, (64, 32)).all()
    assert covered_cells(None, K, E, grid, (64, 32)).all()
    holed = full.clone()
    holed[..., 24:, :] = False  # the bottom rows: the near ground
    cover = covered_cells(holed, K, E, grid, (64, 32))[0]
    # Cells 4-10 m ahead fall in the hole; nearer ones are out of view (not a hole), far ones kept.
    assert (~cover[4:11]).any(1).all() and cover[:4].all() and cover[11:].all()


def test_kendall_tau_and_summary():
    assert kendall_tau([1, 2, 3, 4], [1, 2, 3, 4]) == 1.0
    assert kendall_tau([1, 2, 3, 4], [4, 3, 2, 1]) == -1.0
    assert kendall_tau([1, 1], [1, 1]) is None
    assert math.isclose(kendall_tau([1, 2, 3], [1, 3, 2]), 1 / 3)
    rows = [{"experiment": "p", "synthesizer": "s", "model": "source", "rig": t, "seed": s,
             "yaw": 0.0, "pitch": float(k), "roll": 0.0, "height": 0.0, "depth": 0.0, "lateral": 0.0,
             "predicted": 0.3 - 0.01 * k + 0.01 * s, "predicted_covered": 0.3 - 0.01 * k, "measured": 0.3 - 0.02 * k,
             "error": None, "source_iou": 0.3}
            for k, t in enumerate(["a", "b", "c"]) for s in (0, 1)]
    for r in rows:
        r["error"] = r["predicted"] - r["measured"]
    overall = summarize_previews(rows, ["a", "b", "c"])["overall"][0]
    assert overall["exact_order"] == 2 and overall["tau"] == 1.0
    assert math.isclose(overall["mae_covered"], (0 + 0.01 + 0.02) / 3)
    assert overall["mae_half"] is not None  # two seeds: an interval


TINY_WORLD = {"seed": 3, "scenes": {"train": 1, "test": 1}, "frames_per_scene": 3, "image_size": [64, 32], "blocks": 1,
              "moving_vehicles": 4, "pedestrians": 0, "lidar": False}


def test_known_answer_the_true_target_view_predicts_the_measured_iou(tmp_path, one_torch_thread):
    """A synthesizer that returns the true target view makes the preview equal the measurement."""
    world = json.dumps(TINY_WORLD)
    text = f"""
name: known
data: {{adapter: procedural, options: {world}}}
rigs:
  source: {{preset: nuscenes_front, resize: [64, 32]}}
  targets: [{{perturb: {{pitch: -6}}}}, {{perturb: {{height: 0.5}}}}, {{perturb: {{depth: 1.0}}}}]
grid: {{x: [0, 30], y: [-15, 15], resolution: 1.0, min_visibility: 0.1}}
model: {{name: boring, options: {{channels: 4}}}}
synthesizers:
  true_view: {{name: true_view, options: {{world: {world}, split: test}}}}
  homography: {{name: homography}}
experiments:
  - {{kind: source}}
  - {{kind: preview, synthesizer: true_view}}
  - {{kind: preview, synthesizer: homography}}
train: {{max_steps: 3, batch_size: 2}}
trainer: {{enable_progress_bar: false, accelerator: cpu}}
outputs: {{examples: 1, plots: false, html: false}}
"""
    recipe, plan = load(write(tmp_path, text), reg=registry(procedural=True))
    out = tmp_path / "out"
    execute(plan, recipe, out, quiet=True, jobs=1)
    rows = json.loads((out / "results.json").read_text())["preview"]["rows"]
    exact = [r for r in rows if r["synthesizer"] == "true_view"]
    assert len(exact) == 3
    for r in exact:
        assert r["predicted"] == r["measured"] and r["predicted_covered"] == r["measured"], r
        assert r["covered_cells"] == 1.0
    # The homography is exact for the rotation up to the strip it cannot fill; it predicts something.
    warped = {r["rig"]: r for r in rows if r["synthesizer"] == "homography"}
    assert warped["pitch-6"]["covered_cells"] < 1.0


NUSC_RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "nuscenes_preview.yaml"


def test_nuscenes_preview_on_an_export_has_no_target_rig_stage(nuscenes_town, tmp_path, one_torch_thread):
    from vrkit.registry import default_registry

    options = {"stride": 8, "depth": [2.0, 18.0, 4.0], "channels": 8, "bev_channels": 8}
    grid = BEVGrid(x=(0.0, 50.0), y=(-25.0, 25.0), resolution=0.5, classes={"vehicle": ["vehicle.*"]})
    checkpoint = tmp_path / "model.pt"
    torch.save(default_registry().create("bev_models", "lss", grid=grid, **options).state_dict(), checkpoint)
    overrides = [f"data.options.root={nuscenes_town}", f"model.checkpoint={checkpoint}", "data.options.version=v1.0-vrkit",
                 "data.options.ego_frame=camera", "data.options.image_size=[64, 32]",
                 "rigs.source={preset: nuscenes_front, resize: [64, 32]}", f"model.options={json.dumps(options)}",
                 "trainer.enable_progress_bar=false", "trainer.accelerator=cpu", "outputs.plots=false", "outputs.html=false"]
    recipe = load_recipe(NUSC_RECIPE, overrides)
    plan = build_plan(recipe)
    # Only the source rig's test split is read; the targets exist only as synthesized frames.
    assert [s.id for s in plan.of_kind("prepare")] == ["prepare/source/test"]
    assert all(s.deps == ("prepare/source/test",) for s in plan.of_kind("transform"))
    for s in plan.of_kind("evaluate"):
        assert s.info["kind"] == "preview" or s.info["rig"] == "source", s.id
    assert len([s for s in plan.of_kind("evaluate") if s.info["kind"] == "preview"]) == len(recipe.targets) == 8
    out = tmp_path / "out"
    execute(plan, recipe, out, quiet=True)
    res = json.loads((out / "results.json").read_text())
    rows = res["preview"]["rows"]
    assert len(rows) == 8 and all(r["measured"] is None and r["source_iou"] is not None for r in rows)
    assert "## Preview: predicted against measured IoU" in (out / "report.md").read_text()


def test_the_shipped_preview_recipe_plans_predictions_beside_measurements():
    recipe = load_recipe(Path(__file__).resolve().parents[1] / "recipes" / "preview.yaml")
    plan = build_plan(recipe)
    previews = [s for s in plan.of_kind("evaluate") if s.info["kind"] == "preview"]
    by_synth: dict[str, list[str]] = {}
    for s in previews:
        by_synth.setdefault(s.info["synthesizer"], []).append(s.info["rig"])
        assert s.info["measured"] in plan and plan[s.info["measured"]].info["experiment"] == "source"
    assert len(by_synth["homography"]) == 11 and sorted(by_synth["worldsheet"]) == ["depth+1.50", "height+0.20", "height+0.80"]
    assert len(plan.of_kind("train")) == 1 and len(plan.of_kind("fit")) == 1
