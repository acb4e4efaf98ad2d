"""Rendering ahead of the prepare stages: each scene loaded once for every rig, optionally in worker processes."""

import warnings

import numpy as np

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
