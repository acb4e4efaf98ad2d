import subprocess
import sys

import numpy as np
import pytest

from vrkit.cache import atomic_path, atomic_write_text, stable_hash


def test_stable_hash_is_order_independent_exact_and_the_same_in_another_process():
    assert stable_hash({"a": 1, "b": [1.5]}) == stable_hash({"b": [1.5], "a": 1})
    assert stable_hash({"x": 0.1 + 0.2}) != stable_hash({"x": 0.3})
    assert stable_hash(np.arange(3.0)) != stable_hash(np.arange(3))
    code = "from vrkit.cache import stable_hash; print(stable_hash({'b': [1.5], 'a': 1}))"
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert other == stable_hash({"a": 1, "b": [1.5]})
    with pytest.raises(TypeError, match="cannot hash"):
        stable_hash(object())


def test_atomic_path_keeps_the_old_file_when_writing_fails(tmp_path):
    target = tmp_path / "results.csv"
    atomic_write_text(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["results.csv"]


def test_atomic_writes_get_the_usual_permissions(tmp_path):
    import os

    mask = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "frame.json", "{}")
        assert path.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600
    finally:
        os.umask(mask)
