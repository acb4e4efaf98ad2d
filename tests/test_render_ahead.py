"""Rendering ahead of the prepare stages: each scene loaded once for every rig, optionally in worker processes."""

import os
import warnings

import numpy as np
import pytest

from vrkit.render.frames import SceneLoader, render_ahead
from vrkit_procedural import ProceduralWorld


def _world(cache, monkeypatch):
    monkeypatch.setenv("VRKIT_CACHE", str(cache))
    return ProceduralWorld(scenes={"train": 1, "test": 2}, towns={"train": 1, "test": 1}, frames_per_scene=2, lidar=False,
                           image_size=(48, 32), blocks=1)


def test_each_scene_is_loaded_once_for_every_rig_that_sees_it(tmp_path, monkeypatch):
    world = _world(tmp_path, monkeypatch)
    rig = world.source_rig()
    sets = [world.frames("test", rig), world.frames("test", rig.perturb(pitch=0.05))]
    sets[0].loader._memo.clear()
    loads = []
    load = SceneLoader.__call__

    def counting(self, key, shadows=True):
        loads.append(str(key))
        return load(self, key, shadows)

    monkeypatch.setattr(SceneLoader, "__call__", counting)
    assert render_ahead(sets, workers=1) == (8, 2, 1)  # 2 rigs x 2 scenes x 2 frames, in 2 scene jobs
    assert all(not f.missing() for f in sets)
    # scene by scene: the loader is asked for scene A four times, then scene B four times
    assert len(loads) == 8 and loads[:4] == [loads[0]] * 4 and loads[4:] == [loads[4]] * 4 and loads[0] != loads[4]
    assert render_ahead(sets, workers=1) == (0, 0, 1)  # everything cached: nothing to do


def test_worker_processes_render_the_same_frames(tmp_path, monkeypatch):
    world = _world(tmp_path / "here", monkeypatch)
    frames = world.frames("test", world.source_rig())
    expected = [frames.arrays(k) for k in range(len(frames))]
    world = _world(tmp_path / "workers", monkeypatch)
    frames = world.frames("test", world.source_rig())
    assert len(frames.missing()) == 4
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert render_ahead([frames], workers=2) == (4, 2, 2)
    fallbacks = [w for w in caught if "render worker" in str(w.message)]
    assert not fallbacks, fallbacks[0].message  # the workers rendered, not this process
    assert not frames.missing()
    for k, want in enumerate(expected):
        got = frames.arrays(k)
        assert got.keys() == want.keys()
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_a_loader_that_cannot_travel_renders_here_and_says_so(tmp_path, monkeypatch):
    world = _world(tmp_path, monkeypatch)
    frames = world.frames("test", world.source_rig())
    load = frames.loader._load
    frames.loader._load = lambda key: load(key)  # a lambda cannot be pickled into a worker process
    assert render_ahead([frames], workers=2) == (4, 2, 1)  # one process, as the run's summary line prints
    assert not frames.missing()


def test_a_scene_that_fails_is_left_to_its_prepare_stage(tmp_path, monkeypatch):
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.runner.stages import render_ahead_of

    monkeypatch.setenv("VRKIT_CACHE", str(tmp_path / "cache"))
    recipe = load_recipe("recipes/smoke.yaml", [f"outputs.dir={tmp_path / 'run'}"])
    prepares = build_plan(recipe).of_kind("prepare")

    def broken(self, key, shadows=True):
        raise ValueError("a bug in a scene loader")

    monkeypatch.setattr(SceneLoader, "__call__", broken)
    assert render_ahead_of(recipe, prepares, {}, workers=1) == (0, 0, 0)  # no traceback from the pass itself


def test_default_jobs_follow_the_environment_and_stay_bounded(monkeypatch):
    import pytest

    from vrkit.errors import ConfigError
    from vrkit.runner import MAX_DEFAULT_JOBS, default_jobs

    monkeypatch.setenv("VRKIT_JOBS", "3")
    assert default_jobs() == 3
    monkeypatch.setenv("VRKIT_JOBS", "many")
    with pytest.raises(ConfigError, match="VRKIT_JOBS='many': expected a whole number"):
        default_jobs()
    monkeypatch.delenv("VRKIT_JOBS")
    assert 1 <= default_jobs() <= MAX_DEFAULT_JOBS



def test_a_bad_vrkit_jobs_is_refused_before_the_run_folder_exists(tmp_path, monkeypatch):
    import pytest

    from vrkit.errors import ConfigError
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.runner import execute

    out = tmp_path / "run"
    recipe = load_recipe("recipes/smoke.yaml", [f"outputs.dir={out}"])
    monkeypatch.setenv("VRKIT_JOBS", "two")
    with pytest.raises(ConfigError, match="VRKIT_JOBS='two'"):
        execute(build_plan(recipe), recipe, out, quiet=True)
    assert not out.exists()


def _clean(frames):
    return [frames.arrays(k) for k in range(len(frames))]


def _same(a, b) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[n], b[n]) for n in a)


@pytest.mark.parametrize("damage", ["truncated", "zeroed", "not a zip", "empty"])
def test_a_damaged_cached_frame_is_named_in_one_line_and_rendered_again(tmp_path, monkeypatch, capsys, damage):
    world = _world(tmp_path, monkeypatch)
    frames = world.frames("train", world.source_rig())
    clean = _clean(frames)
    path = frames.cache_path(1)
    data = path.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 2], "zeroed": data[:100] + bytes(len(data) - 200) + data[-100:],
                      "not a zip": b"garbage " * 40, "empty": b""}[damage])
    capsys.readouterr()
    again = _clean(frames)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"vrkit: warning: render cache file {path} is damaged (")
    assert lines[0].endswith("rendering that frame again")
    assert all(_same(a, b) for a, b in zip(again, clean))
    with np.load(path) as rewritten:  # rewritten whole
        assert _same(dict(rewritten), clean[1])
    _clean(frames)
    assert capsys.readouterr().err == ""  # and read from the cache after that


def test_a_run_reading_a_damaged_frame_prepares_what_a_clean_run_prepares(tmp_path, monkeypatch, capsys):
    import torch

    from vrkit.recipes import build_plan, load_recipe
    from vrkit.runner import execute, stage_folders

    monkeypatch.setenv("VRKIT_CACHE", str(tmp_path / "cache"))
    recipe_file = tmp_path / "r.yaml"
    recipe_file.write_text(RECIPE)
    recipe = load_recipe(recipe_file)
    plan = build_plan(recipe).select(["prepare/*"])
    execute(plan, recipe, tmp_path / "clean", quiet=True)
    cached = sorted((tmp_path / "cache" / "procedural" / "frames").rglob("*.npz"))
    cached[0].write_bytes(cached[0].read_bytes()[:-300])
    capsys.readouterr()
    execute(plan, recipe, tmp_path / "damaged", quiet=True)
    assert f"render cache file {cached[0]} is damaged" in capsys.readouterr().err
    for (stage, a), b in zip(stage_folders(plan, tmp_path / "clean").items(), stage_folders(plan, tmp_path / "damaged").values()):
        if stage.startswith("prepare/"):
            x, y = (torch.load(f / "frames.pt", weights_only=True) for f in (a, b))
            assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x if isinstance(x[k], torch.Tensor))


RECIPE = """\
name: r
data:
  adapter: procedural
  options: {scenes: {train: 1, test: 1}, frames_per_scene: 2, blocks: 1, moving_vehicles: 2, pedestrians: 1, lidar: false}
rigs:
  source: {preset: nuscenes_front, resize: [48, 32]}
grid: {x: [0.0, 16.0], y: [-8.0, 8.0], resolution: 1.0, classes: {vehicle: ["vehicle.*"]}}
model: {name: lss}
experiments: [{kind: source}]
"""


def test_a_scene_another_run_is_rendering_is_waited_for_and_not_rendered_twice(tmp_path, monkeypatch, capsys):
    import threading
    import time

    from vrkit.cache import file_lock
    from vrkit.render.frames import _render_entry, _scene_jobs

    world = _world(tmp_path, monkeypatch)
    frames = world.scene_frames(world.scene_specs("test")[0], world.source_rig())
    [(_, items, lock)] = _scene_jobs([frames])
    held, release = threading.Event(), threading.Event()

    def other_run():  # holds the scene's lock while it renders the frames
        with file_lock(lock):
            held.set()
            release.wait(20)
            for entry, settings, path in items:
                _render_entry(frames.loader, entry, settings, path)

    other = threading.Thread(target=other_run)
    other.start()
    assert held.wait(20)
    result = {}
    this = threading.Thread(target=lambda: result.update(done=render_ahead([frames], workers=1)))
    this.start()
    err, deadline = "", time.monotonic() + 20
    while "being rendered by another run" not in err and time.monotonic() < deadline:
        time.sleep(0.05)
        err += capsys.readouterr().err
    release.set()
    other.join(20)
    this.join(20)
    [line] = err.splitlines()
    assert f"(pid {os.getpid()})" in line and str(lock) in line
    assert result["done"] == (0, 1, 1)  # this run waited, then found every frame rendered
    assert not frames.missing()
