"""Ctrl-C, as a terminal sends it (SIGINT to the whole process group), during a real ``vrkit run``.

A run stopped this way prints ``vrkit: interrupted`` and no traceback, exits 130, keeps every
stage and frame it finished, and the next run goes on from there.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(not hasattr(os, "killpg"), reason="needs POSIX process groups")

TINY = """\
    name: tiny
    data:
      adapter: procedural
      options: {{scenes: {{train: {train}, test: 1}}, frames_per_scene: {frames}, blocks: 1, moving_vehicles: 2,
                 pedestrians: 1, lidar: false}}
    rigs:
      source: {{preset: nuscenes_front, resize: [64, 32]}}
    grid: {{x: [0.0, 16.0], y: [-8.0, 8.0], resolution: 1.0, classes: {{vehicle: ["vehicle.*"]}}}}
    model: {{name: lss}}
    train: {{batch_size: 2, max_steps: 100000}}
    trainer: {{enable_progress_bar: true}}
    experiments: [{{kind: source}}]
    outputs: {{plots: false, html: false, examples: 0}}
"""


def _recipe(tmp_path: Path, train: int = 1, frames: int = 2) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(textwrap.dedent(TINY.format(train=train, frames=frames)))
    return path


def _env(tmp_path: Path, jobs: int) -> dict[str, str]:
    return {**os.environ, "VRKIT_CACHE": str(tmp_path / "cache"), "VRKIT_JOBS": str(jobs), "OMP_NUM_THREADS": "1"}


def _vrkit(args, env, stdout) -> subprocess.Popen:
    # Its own process group, as a terminal's foreground job, and SIGINT not ignored even where
    # the test runner was started in the background (which ignores it in every child).
    return subprocess.Popen([sys.executable, "-m", "vrkit.cli.main", *args], stdout=stdout, stderr=subprocess.PIPE,
                            env=env, preexec_fn=lambda: (signal.signal(signal.SIGINT, signal.SIG_DFL), os.setpgid(0, 0)))


def _interrupt_when(proc: subprocess.Popen, seen, marker: bytes, timeout: float = 120.0) -> str:
    """Ctrl-C the run's process group once ``seen()`` shows ``marker``; the run's stderr."""
    deadline = time.monotonic() + timeout
    while marker not in seen():
        assert proc.poll() is None, f"the run ended before {marker!r}: {proc.communicate()[1].decode()}"
        assert time.monotonic() < deadline, f"no {marker!r} after {timeout} s"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    return err.decode(errors="replace")


def _check_interrupted(proc: subprocess.Popen, text: str) -> None:
    assert proc.returncode == 130, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    assert text.rstrip().splitlines()[-1] == "vrkit: interrupted", text


def test_ctrl_c_during_training_exits_130_and_the_rerun_resumes(tmp_path):
    recipe, out, env = _recipe(tmp_path), tmp_path / "out", _env(tmp_path, 1)
    with (tmp_path / "stdout").open("wb") as stdout:  # where Lightning draws its bar
        proc = _vrkit(["run", str(recipe), "--out", str(out)], env, stdout)
        # The bar's first step: the interrupt lands inside Lightning's fit.
        text = _interrupt_when(proc, lambda: (tmp_path / "stdout").read_bytes(), b"Epoch 0")
    _check_interrupted(proc, text)
    assert not list((out / "stages").glob("*/.tmp-*")), "the stopped training leaves no half-written folder"
    assert not list((out / "stages").glob("train/*")), "nor a finished-looking one"
    again = subprocess.run([sys.executable, "-m", "vrkit.cli.main", "run", str(recipe), "--out", str(out),
                            "--set", "train.max_steps=1"], stderr=subprocess.PIPE, text=True, env=env, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "2 of 5 stages already done" in again.stderr, again.stderr  # both prepare stages kept


def test_ctrl_c_while_frames_render_stops_the_workers_quietly(tmp_path):
    recipe, out, env = _recipe(tmp_path, train=3, frames=3), tmp_path / "out", _env(tmp_path, 2)
    proc = _vrkit(["run", str(recipe), "--out", str(out)], env, subprocess.DEVNULL)
    err = io.BytesIO()

    def seen() -> bytes:
        err.write(os.read(proc.stderr.fileno(), 4096))  # blocks until the run writes: it does, or ends
        return err.getvalue()

    text = err.getvalue().decode() + _interrupt_when(proc, seen, b"rendering the frames")  # first shown once a scene is done
    _check_interrupted(proc, text)
    cached = sorted((tmp_path / "cache" / "procedural" / "frames").rglob("*.npz"))
    assert 3 <= len(cached) < 12, "a scene's frames were kept, and the run stopped before the last scene"
    for path in cached:  # each one whole
        with np.load(path) as data:
            assert data["rgb"].shape[0] == 1
    again = subprocess.run([sys.executable, "-m", "vrkit.cli.main", "run", str(recipe), "--out", str(out),
                            "--only", "prepare/*"], stderr=subprocess.PIPE, text=True, env=env, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"rendered {12 - len(cached)} frame(s)" in again.stderr, again.stderr  # only the missing ones
