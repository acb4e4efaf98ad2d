"""Suite-wide isolation: every test session gets its own empty vrkit cache, and renders in-process.

Renders, generated data sets and stage outputs are cached under ``$VRKIT_CACHE``; sharing the
user's cache would let one run's leftovers hide a bug (or a slow path) in the next.
"""

from pathlib import Path

import pytest
import torch


@pytest.fixture(scope="session", autouse=True)
def _isolated_vrkit_cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("VRKIT_CACHE", str(tmp_path_factory.mktemp("vrkit-cache")))
    # Runs render in this process: a tiny test scene costs less than starting a render worker
    # (tests/test_render_ahead.py runs the worker pool itself).
    mp.setenv("VRKIT_JOBS", "1")
    yield
    mp.undo()


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny tensors gain nothing from threads, and on a shared CPU oversubscription costs ~10x."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def nuscenes_town(tmp_path_factory) -> Path:
    """Another town of the built-in world (seed 5) exported as a nuScenes-format data set (as
    `vrkit export nuscenes`): train and val, two frames each, 64x32, no lidar."""
    from vrkit_nuscenes.export import export_nuscenes
    from vrkit_procedural import ProceduralWorld

    world = ProceduralWorld(seed=5, scenes={"train": 1, "val": 1}, frames_per_scene=2, image_size=(64, 32), blocks=1,
                            moving_vehicles=3, pedestrians=0, lidar=False)
    out = tmp_path_factory.mktemp("nusc") / "town5"
    return export_nuscenes({"train": world.frames("train"), "val": world.frames("val")}, out, image_format="png")
