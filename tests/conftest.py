"""Suite-wide isolation: every test session gets its own empty vrkit cache, and renders in-process.

Renders, generated data sets and stage outputs are cached under ``$VRKIT_CACHE``; sharing the
user's cache would let one run's leftovers hide a bug (or a slow path) in the next.
"""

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
