"""``vrkit export``: bad --frames and bad source options end in one line, with nothing written."""

from __future__ import annotations

import subprocess
import sys

import pytest

from vrkit.cli.main import main


def _export(tmp_path, capsys, *args):
    out = tmp_path / "export"
    code = main(["export", "nuscenes", *args, "--out", str(out)])
    err = capsys.readouterr().err
    return code, err.splitlines(), out


@pytest.mark.parametrize("frames, says", [
    ("0:4:0", "--frames: expected --frames A:B or A:B:STEP with integers and a step other than 0, got '0:4:0'"),
    ("a:b", "--frames: expected --frames A:B or A:B:STEP with integers and a step other than 0, got 'a:b'"),
    ("5:2", "--frames: --frames '5:2' selects no frame of the 3 split 'train' has (0:3)"),
])
def test_frames_that_select_nothing_or_are_not_a_slice_are_refused(tmp_path, capsys, frames, says):
    code, err, out = _export(tmp_path, capsys, "toy:num_frames=3", "--split", "train", "--frames", frames)
    assert code == 2 and err == [f"vrkit: error: {says}"]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_a_negative_number_of_toy_frames_is_refused(tmp_path, capsys):
    code, err, out = _export(tmp_path, capsys, "toy:num_frames=-4")
    assert code == 2 and err == ["vrkit: error: num_frames: expected a whole number of frames >= 0, got -4"]
    assert not out.exists()


def test_render_refuses_a_zero_step_the_same_way(tmp_path, capsys):
    code = main(["render", "procedural:town=1,frames=2,blocks=1", "--frames", "0:4:0", "--out", str(tmp_path / "r")])
    assert code == 2
    assert capsys.readouterr().err.splitlines() == [
        "vrkit: error: --frames: expected --frames A:B or A:B:STEP with integers and a step other than 0, got '0:4:0'"]


def test_native_library_warnings_do_not_reach_the_terminal():
    script = "import cv2, sys; {}cv2.imread('/no/such/image.png'); print('done')"
    quiet = "from vrkit.cli.main import quiet_native_libraries; quiet_native_libraries(); "
    env = {k: v for k, v in __import__("os").environ.items() if k != "OPENCV_LOG_LEVEL"}
    loud = subprocess.run([sys.executable, "-c", script.format("")], capture_output=True, text=True, env=env)
    assert "imread_" in loud.stderr  # what OpenCV prints unless told otherwise
    hushed = subprocess.run([sys.executable, "-c", quiet + script.format("")], capture_output=True, text=True, env=env)
    assert hushed.stdout == "done\n" and hushed.stderr == ""
