"""Values refused before any stage runs, and errors that name the right file, path and plugin."""

from __future__ import annotations

import errno

import pytest

from vrkit.errors import ConfigError, DataError
from vrkit.recipes import PluginRef, load_recipe
from vrkit.runner import OutputError, execute
from vrkit.runner import stages as stage_mod

from test_runner import RECIPE, load, make_registry, run  # noqa: F401 - RECIPE for the fixture

SMALL = ["experiments=[{kind: source}]", "rigs.sweeps=[]"]


@pytest.fixture
def recipe_file(tmp_path):
    path = tmp_path / "r.yaml"
    path.write_text(RECIPE)
    return path


def test_train_image_size_is_held_to_the_cap_the_rigs_obey(recipe_file):
    with pytest.raises(ConfigError) as info:
        load(recipe_file, ["train.image_size=[100000, 100000]"])
    assert str(info.value) == ("--set: train.image_size: 100000x100000 is 10000 M pixels per image (112 GiB as float "
                               "RGB); vrkit takes at most 64 M")
    with pytest.raises(ConfigError, match=r"^--set: experiments\[0\].train.image_size: 9000x9000 is 81 M pixels"):
        load(recipe_file, ["experiments=[{kind: source, train: {image_size: [9000, 9000]}}]"])


def test_a_value_set_with_set_is_named_as_set_not_as_the_file_under_it(recipe_file):
    with pytest.raises(ConfigError) as info:
        load(recipe_file, ["rigs.source.resize=[9000, 9000]"])
    assert str(info.value).startswith("--set: rigs.source: camera 'CAM_FRONT' of rig 'nuscenes_front' is 9000x9000, ")
    recipe_file.write_text(RECIPE.replace("resize: [64, 32]", "resize: [9000, 9000]"))
    with pytest.raises(ConfigError) as info:  # the file's own value is still the file's
        load(recipe_file, ["seed=2"])
    assert str(info.value).startswith(f"{recipe_file}: rigs.source: camera 'CAM_FRONT'")


def test_a_render_cache_that_is_a_file_is_refused_before_anything_is_written(recipe_file, tmp_path, monkeypatch):
    blocker = tmp_path / "cache-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("VRKIT_CACHE", str(blocker / "vrkit"))
    out = tmp_path / "out"
    with pytest.raises(OutputError) as info:
        run(recipe_file, out, SMALL)
    assert str(info.value) == (f"render cache {blocker / 'vrkit'} ($VRKIT_CACHE): {blocker} is a file; set VRKIT_CACHE "
                               "to a folder this user can write")
    assert not out.exists()


def test_a_failing_write_names_the_path_that_failed_not_the_stage_folder(recipe_file, tmp_path, monkeypatch):
    elsewhere = tmp_path / "cache" / "procedural"

    def refused(ctx):
        raise PermissionError(errno.EACCES, "Permission denied", str(elsewhere))

    monkeypatch.setitem(stage_mod.RUNNERS, "prepare", refused)
    with pytest.raises(OutputError) as info:
        run(recipe_file, tmp_path / "out", SMALL)
    assert str(info.value) == f"cannot write {elsewhere}: Permission denied; earlier outputs are intact"


def test_a_run_that_fails_before_finishing_anything_leaves_no_run_folder(recipe_file, tmp_path, monkeypatch):
    def fails(ctx):
        raise DataError("split 'train' has no frames")

    monkeypatch.setitem(stage_mod.RUNNERS, "prepare", fails)
    out = tmp_path / "out"
    with pytest.raises(DataError):
        run(recipe_file, out, SMALL)
    assert not out.exists()
    out.mkdir()  # a folder that was there before is the user's: it stays, with what the run tried
    with pytest.raises(DataError):
        run(recipe_file, out, SMALL)
    assert out.is_dir() and list((out / "stages" / ".locks").iterdir())


def test_a_run_that_fails_after_finishing_a_stage_keeps_it(recipe_file, tmp_path, monkeypatch):
    def fails(ctx):
        raise DataError("no")

    monkeypatch.setitem(stage_mod.RUNNERS, "train", fails)
    out = tmp_path / "out"
    with pytest.raises(DataError):
        run(recipe_file, out, SMALL)
    assert list((out / "stages" / "prepare").glob("*/done.json"))


def test_plugins_are_named_as_registered_with_their_distribution():
    assert PluginRef("bev_models", "acme_bad_shape", distribution="acme-vr").label == \
        "bev_models plugin 'acme_bad_shape' from acme-vr"
    assert PluginRef("bev_models", "odd", distribution="<in-process>").label == "bev_models plugin 'odd'"
