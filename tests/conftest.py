"""Suite-wide isolation: every test session gets its own empty vrkit cache.

Renders, generated data sets and stage outputs are cached under ``$VRKIT_CACHE``; sharing the
user's cache would let one run's leftovers hide a bug (or a slow path) in the next.
"""

import pytest


@pytest.fixture(scope="session", autouse=True)
def _isolated_vrkit_cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("VRKIT_CACHE", str(tmp_path_factory.mktemp("vrkit-cache")))
    yield
    mp.undo()
