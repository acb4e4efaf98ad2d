"""Recipes: schema, include, --set overrides, validation errors, typed objects, the shipped recipes."""

from __future__ import annotations

import math
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Sequence

import pytest
import yaml
from fixtures.thirdparty import third_party_plugin  # noqa: F401  (a fixture: B's throw-away plugin distribution)

from vrkit.errors import ConfigError
from vrkit.recipes import RECIPE, load_recipe, parse_override, read_recipe, schema_reference
from vrkit.recipes.schema import iter_fields
from vrkit.registry import Registry
from vrkit.testing.boring import BoringBEVModel, BoringDataset, BoringSynthesizer

REPO = Path(__file__).resolve().parents[1]


class RenderableDataset(BoringDataset):
    """Stands in for ``procedural``: renders any rig and takes any options (the real one checks its own)."""

    renders_any_rig = True

    def __init__(self, **options) -> None:
        super().__init__()
        self.options = options


class FittedSynthesizer(BoringSynthesizer):
    requires_fit = True

    def __init__(self, iterations: int = 1) -> None:
        super().__init__()
        self.iterations = iterations

    def fit(self, frames, *, trainer=None) -> None:
        pass


def make_registry(entry_points: Sequence[EntryPoint] = ()) -> Registry:
    """The names the shipped recipes use, backed by vrkit.testing's boring plugins."""
    reg = Registry(list(entry_points), disabled=())
    reg.register("datasets", "procedural", RenderableDataset)
    reg.register("datasets", "recorded", BoringDataset)
    reg.register("bev_models", "lss", BoringBEVModel)
    reg.register("synthesizers", "homography", BoringSynthesizer)
    reg.register("synthesizers", "learned", FittedSynthesizer)
    return reg


BASE = """
name: t
data: {adapter: procedural}
rigs:
  source: {preset: nuscenes_front, resize: [176, 96]}
  targets: [{perturb: {pitch: -5}}]
  sweeps: [{pitch: {from: -2, to: 2, step: 2}}]
grid: {x: [0, 50], y: [-25, 25], resolution: 0.5}
model: {name: lss}
experiments: [{kind: source}, {kind: oracle}]
"""


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def load(path, overrides=(), registry=None):
    return load_recipe(path, overrides, registry=registry or make_registry())


def error_of(path, overrides=(), registry=None) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load(path, overrides, registry)
    return info.value


# -- the schema documents itself --------------------------------------------------------------


def test_every_field_has_help_and_the_reference_lists_every_section():
    fields = list(iter_fields())
    assert len(fields) > 40
    assert [k for k, f in fields if not f.help.strip()] == []
    text = schema_reference()
    for section in ("data", "rigs", "grid", "model", "synthesizers", "experiments", "train", "trainer", "outputs",
                    "seed", "name", "include"):
        assert section in text
    assert "experiments[].fractions: a non-empty list, each item a number in (0, 1]; default [1.0]" in text
    assert "(nvs only)" in text and "include: a file name" in text
    assert set(RECIPE.fields) == {"name", "seed", "seeds", "data", "rigs", "grid", "model", "synthesizers", "experiments",
                                  "train", "trainer", "outputs"}


# -- a valid recipe -----------------------------------------------------------------------------


def test_minimal_recipe_resolves_defaults_rigs_and_experiments(tmp_path):
    r = load(write(tmp_path, "r.yaml", BASE))
    assert r.name == "t" and r.seed == 0
    assert r.data.adapter.name == "procedural" and r.data.train_split == "train" and r.data.test_split == "test"
    assert r.data.adapter.cls is RenderableDataset
    assert (r.source_rig.cameras[0].width, r.source_rig.cameras[0].height) == (176, 96)
    # explicit target first, then the sweep's points, all named in recipe units
    assert r.target_names == ("pitch-5", "pitch-2", "pitch+0", "pitch+2")
    assert r.rig("pitch-5").deltas["pitch"] == pytest.approx(math.radians(-5))
    assert r.rig("pitch+2").deltas["pitch"] == pytest.approx(math.radians(2))
    assert dict(r.rig("pitch+0").deltas) == {}
    assert r.grid.shape == (1, 100, 100)
    assert r.model.kind == "bev_models" and r.model.options == {}
    assert [e.name for e in r.experiments] == ["source", "oracle"]
    assert r.experiments[1].targets == r.target_names
    assert r.train.max_steps == 1000 and r.train.image_size is None
    assert r.trainer == {}
    assert str(r.outputs.dir) == str(Path("runs") / "t")
    cfg = r.to_dict()
    assert cfg["train"]["batch_size"] == 8 and cfg["outputs"]["examples"] == 4
    assert cfg["experiments"][0] == {"kind": "source", "name": "source", "targets": "all", "train": {}}


def test_target_rigs_equal_perturbed_source():
    """A target is exactly the source perturbed by its deltas (vrkit.rig does the geometry)."""
    import tempfile

    folder = Path(tempfile.mkdtemp())
    r = load(write(folder, "r.yaml", BASE))
    expected = r.source_rig.perturb(pitch=math.radians(-5))
    assert [c.sensor_to_ego.tolist() for c in r.rig("pitch-5").cameras] == [
        c.sensor_to_ego.tolist() for c in expected.cameras
    ]


def test_paired_sweep_and_named_targets(tmp_path):
    text = BASE.replace(
        "sweeps: [{pitch: {from: -2, to: 2, step: 2}}]",
        "sweeps: [{pitch: {from: -8, to: 8, step: 8}, height: {from: -0.4, to: 0.4, step: 0.4}}]",
    ).replace("targets: [{perturb: {pitch: -5}}]", "targets: [{name: tall, perturb: {height: 0.8}}]")
    r = load(write(tmp_path, "r.yaml", text))
    assert r.target_names == ("tall", "pitch-8_height-0.40", "pitch+0_height+0.00", "pitch+8_height+0.40")
    last = r.rig("pitch+8_height+0.40").deltas
    assert last["pitch"] == pytest.approx(math.radians(8)) and last["height"] == pytest.approx(0.4)
    assert r.rig("tall").deltas == {"height": pytest.approx(0.8)}


def test_duplicate_target_names_are_refused(tmp_path):
    text = BASE.replace("targets: [{perturb: {pitch: -5}}]", "targets: [{perturb: {pitch: 2}}]")
    err = error_of(write(tmp_path, "r.yaml", text))
    assert "rigs.sweeps[0]" in str(err) and "duplicate target name 'pitch+2'" in str(err)
    assert "rigs.targets[0]" in str(err)


def test_explicit_target_rig_from_a_relative_file(tmp_path):
    from vrkit.rig import preset

    preset("nuscenes_front").resized(176, 96).renamed("other").save(tmp_path / "rigs" / "other.yaml")
    text = BASE.replace("targets: [{perturb: {pitch: -5}}]", "targets: [{rig: rigs/other.yaml}]")
    r = load(write(tmp_path, "sub/../r.yaml", text))
    assert r.target_names[0] == "other"
    assert Path(r.to_dict()["rigs"]["targets"][0]["rig"]).is_absolute()
    # source* passes the source calibration with the target images: the cameras must correspond
    preset("nuscenes_6cam").save(tmp_path / "rigs" / "six.yaml")
    six = tmp_path / "rigs" / "six.yaml"  # paths given with --set are relative to the working directory
    err = error_of(tmp_path / "r.yaml", [f"rigs.targets[0].rig={six}", "experiments[0].kind=source_star"])
    assert err.key == "experiments[0].targets" and "needs target rigs with the source's cameras" in str(err)


def test_a_json_rig_beside_the_recipe_is_a_rig_file(tmp_path):
    import json

    from vrkit.cli.rig import rig_summary
    from vrkit.rig import preset

    # what `vrkit rig show --json` prints, saved next to the recipe and named without a folder
    (tmp_path / "other.json").write_text(json.dumps(rig_summary(preset("nuscenes_front").resized(176, 96).renamed("other"))))
    r = load(write(tmp_path, "r.yaml", BASE.replace("targets: [{perturb: {pitch: -5}}]", "targets: [{rig: other.json}]")))
    assert r.target_names[0] == "other" and r.to_dict()["rigs"]["targets"][0]["rig"] == str(tmp_path / "other.json")


def test_yaml_1_1_exponent_strings_are_numbers(tmp_path):
    r = load(write(tmp_path, "r.yaml", BASE + "train: {lr: 1e-3, weight_decay: 1e-7}\n"))
    assert r.train.lr == 1e-3 and r.train.weight_decay == 1e-7


def test_experiment_names_default_readable_and_unique(tmp_path):
    text = BASE.replace(
        "experiments: [{kind: source}, {kind: oracle}]",
        "synthesizers: {homography: {name: homography}}\n"
        "experiments: [{kind: source}, {kind: source}, {kind: nvs, fractions: [0.5]}, "
        "{kind: nvs, multi_rig: true}, {kind: oracle, name: source-3}]",
    )
    r = load(write(tmp_path, "r.yaml", text))
    assert [e.name for e in r.experiments] == ["source", "source-2", "nvs_homography", "nvs_homography_multi", "source-3"]
    nvs = r.experiments[2]
    assert nvs.synthesizer == "homography" and nvs.fractions == (0.5,) and not nvs.multi_rig
    assert r.experiments[3].fractions == (1.0,) and r.experiments[3].multi_rig


def test_extrinsic_aug_bounds_default_to_the_targets_rotation_range(tmp_path):
    text = BASE.replace("experiments: [{kind: source}, {kind: oracle}]",
                        "experiments: [{kind: extrinsic_aug}, {kind: extrinsic_aug, bounds: {yaw: [-3, 3]}}]")
    r = load(write(tmp_path, "r.yaml", text))
    derived, given = r.experiments[0].bounds, r.experiments[1].bounds
    assert derived["pitch"] == pytest.approx((math.radians(-5), math.radians(2)))
    assert derived["yaw"] == (0.0, 0.0) and derived["roll"] == (0.0, 0.0)
    assert given["yaw"] == pytest.approx((math.radians(-3), math.radians(3))) and given["pitch"] == (0.0, 0.0)
    assert r.to_dict()["experiments"][0]["bounds"]["pitch"] == pytest.approx([-5.0, 2.0])


def test_per_experiment_train_overrides(tmp_path):
    text = BASE.replace("{kind: oracle}", "{kind: oracle, train: {max_steps: 7}}") + "train: {max_steps: 50}\n"
    r = load(write(tmp_path, "r.yaml", text))
    assert r.experiments[0].train.max_steps == 50 and r.experiments[1].train.max_steps == 7
    assert r.experiments[1].train.batch_size == r.train.batch_size


def test_to_dict_reloads_to_the_same_recipe(tmp_path):
    r = load(write(tmp_path, "r.yaml", BASE), ["train.max_steps=12"])
    again = load(write(tmp_path, "resolved.yaml", yaml.safe_dump(r.to_dict())))
    assert again.to_dict() == r.to_dict()
    assert again.targets == r.targets and again.source_rig == r.source_rig
    assert again.section_hash("train") == r.section_hash("train")
    assert r.section_hash("train") != load(tmp_path / "r.yaml").section_hash("train")
    with pytest.raises(ConfigError, match="unknown recipe section 'trian'"):
        r.section_hash("trian")


# -- include and --set ----------------------------------------------------------------------------


def test_include_merges_mappings_replaces_lists_and_set_wins(tmp_path):
    write(tmp_path, "base/base.yaml", BASE + "train: {lr: 0.001, batch_size: 4}\noutputs: {examples: 2}\n")
    child = write(tmp_path, "child.yaml", "include: base/base.yaml\nname: child\n"
                  "train: {lr: 0.002}\nexperiments: [{kind: source}]\n")
    r = load(child)
    assert r.name == "child"
    assert r.train.lr == 0.002 and r.train.batch_size == 4  # mapping merged key by key
    assert [e.kind for e in r.experiments] == ["source"]  # list replaced, not appended
    assert r.outputs.examples == 2
    r = load(child, ["train.lr=0.003", "experiments[0].kind=oracle", "rigs.sweeps=[]", "seed=7"])
    assert r.train.lr == 0.003 and r.experiments[0].kind == "oracle" and r.seed == 7
    assert r.target_names == ("pitch-5",)
    r = load(child, ["experiments[1]={kind: oracle, name: extra}"])  # one past the end appends
    assert [e.name for e in r.experiments] == ["source", "extra"]


def test_include_list_order_and_nested_relative_paths(tmp_path):
    write(tmp_path, "a/one.yaml", "train: {lr: 0.1, max_steps: 3}\n")
    write(tmp_path, "a/two.yaml", "include: one.yaml\ntrain: {lr: 0.2}\n")
    write(tmp_path, "a/base.yaml", BASE)
    child = write(tmp_path, "c.yaml", "include: [a/base.yaml, a/two.yaml]\n")
    r = load(child)
    assert (r.train.lr, r.train.max_steps) == (0.2, 3)


def test_include_cycle_and_missing_include_are_refused(tmp_path):
    write(tmp_path, "a.yaml", "include: b.yaml\n")
    write(tmp_path, "b.yaml", "include: a.yaml\n")
    err = error_of(tmp_path / "a.yaml")
    assert "include cycle" in str(err) and err.key == "include" and "b.yaml" in err.file
    err = error_of(write(tmp_path, "c.yaml", "include: nowhere.yaml\n" + BASE))
    assert err.key == "include" and err.file.endswith("c.yaml") and "nowhere.yaml" in str(err)


def test_parse_override_forms():
    assert parse_override("a.b=c") == (("a", "b"), "c")
    assert parse_override("experiments[2].fractions=[0.25, 0.5]") == (("experiments", 2, "fractions"), [0.25, 0.5])
    assert parse_override("trainer={devices: 2}") == (("trainer",), {"devices": 2})
    assert parse_override("outputs.dir=") == (("outputs", "dir"), None)
    assert parse_override("x[-1]=true") == (("x", -1), True)
    for bad in ("noequals", "a..b=1", "a[x]=1", "=3", "a.b=[1,"):
        with pytest.raises(ConfigError) as info:
            parse_override(bad)
        assert info.value.file == "--set"


def test_read_recipe_records_which_file_set_each_key(tmp_path):
    write(tmp_path, "base.yaml", BASE)
    child = write(tmp_path, "child.yaml", "include: base.yaml\ntrain: {lr: 0.5}\n")
    data, origin = read_recipe(child, ["train.max_steps=3", "experiments[-1].name=last"])
    assert data["train"] == {"lr": 0.5, "max_steps": 3}
    assert data["experiments"][1] == {"kind": "oracle", "name": "last"}
    assert origin[("experiments", 1, "name")] == "--set"
    assert origin[("train", "lr")].endswith("child.yaml")
    assert origin[("model", "name")].endswith("base.yaml")
    assert origin[("train", "max_steps")] == "--set"


# -- one-line errors naming file, key path and what was expected ------------------------------------


ERRORS = [
    # (recipe text replacements or appended text, overrides, file suffix, key path, message fragment)
    ("train: {lrr: 0.1}", (), "r.yaml", "train.lrr", "unknown key 'lrr'; did you mean 'lr'?"),
    ("experiment: []", (), "r.yaml", "experiment", "did you mean 'experiments'?"),
    ("train: {batch_size: big}", (), "r.yaml", "train.batch_size", "expected an integer >= 1, got 'big'"),
    ("train: {batch_size: 0}", (), "r.yaml", "train.batch_size", "expected an integer >= 1, got 0"),
    ("train: {augment: 3}", (), "r.yaml", "train.augment", "expected true or false"),
    ("train: {schedule: cosin}", (), "r.yaml", "train.schedule", "did you mean 'cosine'?"),
    ("", ("grid.resolution=0.3",), "r.yaml", "grid.x", "whole number"),  # the file set x, which no longer fits
    ("trainer: {devics: 2}", (), "r.yaml", "trainer.devics", "did you mean 'devices'?"),
    ("trainer: {max_steps: 2}", (), "r.yaml", "trainer.max_steps", "set train.max_steps instead"),
    ("trainer: {gradient_clip_val: 5}", (), "r.yaml", "trainer.gradient_clip_val", "set train.gradient_clip_val instead"),
    ("train: {optimizer: sgd}", (), "r.yaml", "train.optimizer", "adamw"),
    ("", ("experiments[1].kind=nvs", "experiments[1].fractions=[1.5]"), "--set", "experiments[1].fractions[0]",
     "expected a number in (0, 1], got 1.5"),
    ("", ("experiments[1].kind=nvs",), "r.yaml", "experiments[1].synthesizer",
     "expected one of the keys of synthesizers: (none defined)"),
    ("synthesizers: {homography: {name: homography}}", ("experiments[1]={kind: nvs, synthesizer: homograph}",),
     "--set", "experiments[1].synthesizer", "did you mean 'homography'?"),
    ("", ("experiments[0].targets=[pitch+3]",), "--set", "experiments[0].targets[0]",
     "unknown target rig 'pitch+3'; did you mean 'pitch+2'?"),
    ("", ("experiments[0].kind=sauce",), "--set", "experiments[0].kind", "did you mean 'source'?"),
    ("", ("model.name=lsss",), "--set", "model.name", "unknown bev_models plugin 'lsss'; did you mean 'lss'?"),
    ("", ("model.options={chanels: 4}",), "--set", "model.options.chanels", "did you mean 'channels'?"),
    ("", ("model.options={grid: 4}",), "--set", "model.options.grid", "set by vrkit from the recipe's grid section"),
    ("", ("data.adapter=recorded",), "r.yaml", "experiments[1].kind", "neither renders_any_rig nor serves_named_rigs"),
    ("", ("rigs.source=nuscenes_frnt",), "--set", "rigs.source", "nuscenes_front"),
    ("", ("rigs.sweeps[0]={pitch: [1], yaw: [1, 2]}",), "--set", "rigs.sweeps[0]", "same number of values"),
    ("", ("rigs.sweeps[0]={pich: [1]}",), "--set", "rigs.sweeps[0].pich", "did you mean 'pitch'?"),
    ("", ("rigs.targets[0].perturb={pitch: 5, tilt: 1}",), "--set", "rigs.targets[0].perturb.tilt", "unknown key"),
    ("", ("experiments[7].kind=source",), "--set", "experiments[7]", "index 7 is out of range: experiments has 2 items"),
    ("", ("model.name.x=1",), "--set", "model.name.x", "is a str, not a mapping"),
    ("", ("train[0]=1",), "--set", "train[0]", "it is not a list"),
    ("", ("rigs.targets[0].name=source",), "--set", "rigs.targets[0].name", "reserved for the source rig"),
    ("", ("experiments[0].name=a", "experiments[1].name=a"), "--set", "experiments[1].name",
     "duplicate experiment name 'a'"),
    ("", ("data=null",), "--set", "data", "expected a mapping"),
]


@pytest.mark.parametrize("extra, overrides, file, key, fragment", ERRORS, ids=[e[3] for e in ERRORS])
def test_errors_are_one_line_with_file_and_key_path(tmp_path, extra, overrides, file, key, fragment):
    err = error_of(write(tmp_path, "r.yaml", BASE + extra + "\n"), overrides)
    text = str(err)
    assert "\n" not in text
    assert err.file.endswith(file), text
    assert err.key == key, text
    assert text.startswith(f"{err.file}: {key}: "), text
    assert fragment in text, text


def test_errors_name_the_included_file_that_set_the_value(tmp_path):
    write(tmp_path, "base.yaml", BASE + "train: {max_stepz: 3}\n")
    err = error_of(write(tmp_path, "child.yaml", "include: base.yaml\n"))
    assert err.file.endswith("base.yaml") and err.key == "train.max_stepz"


def test_errors_name_the_override_that_replaced_a_files_block(tmp_path):
    write(tmp_path, "base.yaml", BASE.replace("data: {adapter: procedural}", "data: {adapter: procedural, options: {frames_per_scene: 4}}"))
    child = write(tmp_path, "child.yaml", "include: base.yaml\n")
    # --set replaced the list the file gave: the value at fault is the override's
    assert str(error_of(child, ["grid.x=[5, 1]"])) == "--set: grid.x: expected [min, max] with min < max, got [5.0, 1.0]"
    # --set replaced the whole block: keys the file once set below it are the override's too
    err = error_of(child, ["data={adapter: recorded, options: {num_framez: 2}}"])
    assert err.file == "--set" and err.key == "data.options.num_framez"
    # the file is still named where it set the value
    err = error_of(write(tmp_path, "bad.yaml", "include: base.yaml\ngrid: {x: [5, 1]}\n"), ["grid.resolution=1"])
    assert err.file.endswith("bad.yaml") and err.key == "grid.x"


def test_invalid_yaml_and_missing_sections(tmp_path):
    err = error_of(write(tmp_path, "bad.yaml", "name: [unclosed\n"))
    assert err.file.endswith("bad.yaml") and "invalid YAML at line" in str(err)
    err = error_of(write(tmp_path, "empty.yaml", ""))
    assert err.key == "data" and "missing required key" in str(err)
    err = error_of(write(tmp_path, "list.yaml", "- 1\n"))
    assert "expected a mapping of recipe sections" in str(err)
    err = error_of(tmp_path / "absent.yaml")
    assert err.file.endswith("absent.yaml") and "cannot read" in str(err)


def test_floats_with_an_exponent_and_no_dot_are_numbers_as_in_json():
    from vrkit._yaml import load_yaml

    # PyYAML alone (YAML 1.1) reads 1e-3 as the string '1e-3'
    assert load_yaml("[1e-08, 3E5, -2.5e+3, 1.0e-3, 1, 1_000, 1e, e5, '1e3', 0x1F]") == [
        1e-08, 3e5, -2500.0, 1e-3, 1, 1000, "1e", "e5", "1e3", 31]


def test_a_key_given_twice_is_refused_not_silently_overwritten(tmp_path):
    # PyYAML would keep the second lr; the user meant one of them.
    err = error_of(write(tmp_path, "twice.yaml", BASE + "train:\n  lr: 1.0e-3\n  batch_size: 4\n  lr: 3.0e-3\n"))
    line = BASE.count("\n") + 4
    assert str(err) == f"{err.file}: train.lr: given twice in one mapping (lines {line - 2} and {line}); YAML would keep the last silently"
    assert err.file.endswith("twice.yaml") and err.key == "train.lr"
    err = error_of(write(tmp_path, "list.yaml", BASE.replace("experiments: [{kind: source}, {kind: oracle}]", "experiments: [{kind: source}, {kind: oracle, kind: nvs}]")))
    assert err.key == "experiments[1].kind"
    err = error_of(write(tmp_path, "r.yaml", BASE), ["train={lr: 1, lr: 2}"])
    assert str(err) == "--set: train: the value '{lr: 1, lr: 2}' gives 'lr' twice"
    # the same key in different mappings, and YAML's own merge key overriding, stay fine
    merged, _ = read_recipe(write(tmp_path, "merge.yaml", "x: &d {lr: 0.1, batch_size: 2}\ntrain: {<<: *d, lr: 0.2}\n"))
    assert merged["train"] == {"lr": 0.2, "batch_size": 2} and merged["x"] == {"lr": 0.1, "batch_size": 2}


def test_json_files_refuse_a_key_given_twice_too():
    from vrkit._yaml import DuplicateKeyError, load_json

    assert load_json('{"a": [1, {"b": 2}], "c": null, "d": {"b": 3}}') == {"a": [1, {"b": 2}], "c": None, "d": {"b": 3}}
    with pytest.raises(DuplicateKeyError) as info:
        load_json('{"a": [1, {"b": 2, "b": 3}]}')  # json.loads would give {"a": [1, {"b": 3}]}
    assert info.value.path == ("a", 1, "b") and info.value.reason.startswith("given twice in one JSON object")


def test_a_plugin_that_fails_to_import_fails_validation_with_its_cause(tmp_path):
    broken = EntryPoint("broken", "vrkit_no_such_module_xyz:Model", "vrkit.bev_models")
    err = error_of(write(tmp_path, "r.yaml", BASE), ["model.name=broken"], make_registry([broken]))
    assert err.key == "model.name" and "failed to load" in str(err) and "vrkit_no_such_module_xyz" in str(err)


def test_unknown_plugin_lists_the_installed_ones(tmp_path):
    err = error_of(write(tmp_path, "r.yaml", BASE), ["data.adapter=nuscenes"])
    assert err.key == "data.adapter" and "installed datasets plugins: procedural, recorded" in str(err)


# -- the shipped recipes --------------------------------------------------------------------------


def test_pitch_sweep_recipe_validates():
    # The stand-in "lss" (BoringBEVModel) takes other options than the real one: drop them here.
    r = load(REPO / "recipes" / "pitch_sweep.yaml", ["model.options={}"])
    assert r.name == "pitch_sweep"
    assert r.target_names == ("pitch-8", "pitch-4", "pitch-2", "pitch-1", "pitch+1", "pitch+2", "pitch+4", "pitch+8")
    assert {e.kind for e in r.experiments} == {"source", "source_star", "extrinsic_aug", "nvs", "oracle"}
    cam = r.source_rig.cameras[0]
    assert cam.width * cam.height <= 352 * 128
    assert (r.grid.x, r.grid.y, r.grid.resolution) == ((0.0, 50.0), (-25.0, 25.0), 0.5)
    assert r.model.name == "lss" and r.data.adapter.name == "procedural"
    assert r.experiment("extrinsic_aug").bounds["pitch"] == pytest.approx((math.radians(-8), math.radians(8)))


def test_smoke_recipe_is_tiny():
    r = load(REPO / "recipes" / "smoke.yaml")
    assert len(r.targets) == 2 and r.train.max_steps <= 50


def test_shipped_recipes_validate_with_the_installed_plugins():
    """Against the real entry points, once the first-party plugins they name import."""
    from vrkit.errors import PluginError
    from vrkit.registry import default_registry

    reg = default_registry()
    try:
        reg.get("datasets", "procedural")
        reg.get("bev_models", "lss")
    except PluginError as err:
        pytest.skip(f"first-party plugins not importable yet: {err}")
    for name in ("pitch_sweep", "smoke"):
        recipe = load_recipe(REPO / "recipes" / f"{name}.yaml")
        assert recipe.model.distribution == "vrkit" and recipe.model.version


def test_a_recipe_uses_a_third_party_plugin_by_name(third_party_plugin, tmp_path):
    reg = third_party_plugin.registry()
    reg.register("datasets", "procedural", RenderableDataset)
    path = write(tmp_path, "r.yaml", BASE.replace("model: {name: lss}", "model: {name: acme, options: {gain: 3.0}}"))
    r = load_recipe(path, registry=reg)
    assert (r.model.distribution, r.model.version) == ("acme-bev", "1.2.3")
    assert r.model.cls.__name__ == "AcmeBEV" and r.model.create(grid=r.grid).gain == 3.0
    with pytest.raises(ConfigError, match=r"model\.options\.gian: .*did you mean 'gain'\?"):
        load_recipe(path, ["model.options={gian: 3.0}"], registry=reg)


def test_trainer_keys_read_without_importing_lightning_match_its_signature():
    import inspect

    from vrkit.recipes.loader import trainer_parameters

    lightning = pytest.importorskip("lightning")
    expected = [n for n in inspect.signature(lightning.Trainer.__init__).parameters if n != "self"]
    assert list(trainer_parameters()) == expected


def test_a_recipe_or_rig_file_that_is_not_utf8_is_one_line(tmp_path):
    from vrkit.rig import RigSpec

    recipe = tmp_path / "latin1.yaml"
    recipe.write_bytes("name: caf\xe9\n".encode("latin-1"))
    with pytest.raises(ConfigError) as info:
        load_recipe(recipe)
    assert str(info.value) == f"{recipe}: not a UTF-8 text file (byte 9 is b'\\xe9'); recipes are UTF-8 YAML"
    rig = tmp_path / "rig.yaml"
    rig.write_bytes(b"\xff\xfe name: x\n")
    with pytest.raises(ConfigError, match=r"rig.yaml: not a UTF-8 text file \(byte 0 is b'\\xff'\); rig files are UTF-8 YAML"):
        RigSpec.load(rig)


@pytest.mark.parametrize("setting, message", [
    ("trainer.accelerator=gpus", "trainer.accelerator: expected one of auto, cpu, gpu, cuda, mps, tpu, xla, hpu, got 'gpus'"),
    ("trainer.precision=33", "trainer.precision: expected auto or one of 64-true, 32-true, 16-true, 16-mixed, bf16-true, bf16-mixed (Lightning's names), got 33"),
    ("trainer.devices=0", "trainer.devices: expected 'auto', a count >= 1 (or -1 for all), or device indices like [0, 1], got 0"),
    ("trainer.devices=two", "got 'two'"),
])
def test_trainer_values_lightning_would_refuse_are_refused_at_plan_time(setting, message):
    recipe = Path(__file__).resolve().parents[1] / "recipes" / "smoke.yaml"
    with pytest.raises(ConfigError, match=re_escape(message)):
        load_recipe(recipe, [setting])
    for fine in ("trainer.devices=[0, 1]", "trainer.devices=-1", "trainer.precision=bf16-mixed", "trainer.accelerator=GPU"):
        load_recipe(recipe, [fine])


def re_escape(text):
    import re

    return re.escape(text)


def test_sizes_that_cannot_fit_in_memory_are_refused_with_the_estimate():
    recipe = Path(__file__).resolve().parents[1] / "recipes" / "smoke.yaml"
    with pytest.raises(ConfigError, match=r"grid.resolution: 250000 M cells per map \(931.3 GiB per float32 label map\)"):
        load_recipe(recipe, ["grid.resolution=0.0001"])
    with pytest.raises(ConfigError, match=r"rigs.source: camera 'CAM_FRONT' of rig 'nuscenes_front' is 100000x100000, 10000 M pixels"):
        load_recipe(recipe, ["rigs.source={preset: nuscenes_front, resize: [100000, 100000]}"])
    from vrkit.cli.rig import parse_size

    with pytest.raises(ConfigError, match=r"--size: 100000x100000 is 10000 M pixels per image \(112 GiB as float RGB\)"):
        parse_size("100000x100000")


def test_a_value_the_adapter_refuses_names_the_file_or_override_that_set_it(tmp_path):
    from vrkit.runner.stages import build_adapter

    base_text = (Path("recipes") / "base.yaml").read_text()
    base = tmp_path / "base.yaml"
    base.write_text(base_text)
    top = tmp_path / "top.yaml"
    top.write_text("include: base.yaml\nname: t\nrigs: {sweeps: [{pitch: [1]}]}\nexperiments: [{kind: source}]\n")
    with pytest.raises(ConfigError) as info:
        build_adapter(load_recipe(top, ["data.options.frames_per_scene=0"]), "train")
    assert str(info.value) == "--set: data.options.frames_per_scene: expected at least 1 frame per scene, got 0"
    with pytest.raises(ConfigError) as info:  # base.yaml set data.options.towns; the override changed one key of it
        build_adapter(load_recipe(top, ["data.options.towns.train=0"]), "train")
    assert str(info.value) == "--set: data.options.towns.train: expected at least 1 town, got 0"
    base.write_text(base_text.replace("frames_per_scene: 8", "frames_per_scene: -1"))
    with pytest.raises(ConfigError) as info:  # the included file, not the recipe that includes it
        build_adapter(load_recipe(top), "train")
    assert str(info.value) == f"{base}: data.options.frames_per_scene: expected at least 1 frame per scene, got -1"
    base.write_text(base_text)
    top.write_text(top.read_text() + "data: {options: {towns: {val: 2}}}\n")
    with pytest.raises(ConfigError) as info:
        build_adapter(load_recipe(top), "train")
    assert str(info.value) == (f"{top}: data.options.towns: unknown town group 'val'; "
                               "expected 'train' or 'test' (val uses the training towns)")
