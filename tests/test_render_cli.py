"""``vrkit render``: files per frame, perturbed rigs, one-line errors."""

import json

import cv2
import numpy as np
import pytest

from vrkit.cli.main import main
from vrkit_usd.example import write_example_stage


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("VRKIT_CACHE", str(tmp_path / "cache"))


def test_render_usd_stage_writes_images_depth_semantics_bev_and_json(tmp_path, capsys):
    stage = write_example_stage(tmp_path / "street.usda", frames=3)
    out = tmp_path / "out"
    assert main(["render", str(stage), "--frames", "1:3", "--size", "64x36", "--out", str(out)]) == 0
    assert "wrote 2 frame(s)" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["0001", "0002"]
    files = sorted(p.name for p in (out / "0001").iterdir())
    assert files == ["CAM_FRONT_depth.png", "CAM_FRONT_rgb.png", "CAM_FRONT_semantic.png", "bev.png", "frame.json"]
    info = json.loads((out / "0001" / "frame.json").read_text())
    assert info["rig"]["cameras"][0]["width"] == 64 and len(info["boxes"]) == 2
    depth = cv2.imread(str(out / "0001" / "CAM_FRONT_depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (36, 64) and depth.max() > 1000  # millimetres


def test_perturbed_rig_changes_the_view(tmp_path):
    stage = write_example_stage(tmp_path / "street.usda", frames=1)
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["render", str(stage), "--size", "64x36", "--no-lidar", "--out", str(a)]) == 0
    assert main(["render", str(stage), "--size", "64x36", "--no-lidar", "--perturb", "pitch=-10,height=0.5", "--out", str(b)]) == 0
    sa = cv2.imread(str(a / "0000" / "CAM_FRONT_semantic.png"), 0)
    sb = cv2.imread(str(b / "0000" / "CAM_FRONT_semantic.png"), 0)
    # Looking down from higher up: more ground, less sky.
    assert (sb == 0).sum() < (sa == 0).sum()
    assert json.loads((b / "0000" / "frame.json").read_text())["rig"]["name"] == "street@pitch-10_height+0.50"


def test_bad_scene_is_one_line(tmp_path, capsys):
    assert main(["render", str(tmp_path / "missing.usd"), "--out", str(tmp_path / "o")]) == 2
    assert main(["render", "procedural:tow=1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "missing.usd" in err[0] and "procedural:town=N" in err[1]


def test_frames_that_select_nothing_are_an_error_not_zero_frames_written(tmp_path, capsys):
    stage = write_example_stage(tmp_path / "s.usda")
    assert main(["render", str(stage), "--frames", "500:600", "--size", "64x36", "--out", str(tmp_path / "o")]) == 2
    assert main(["render", "procedural:town=1,frames=-2", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2
    assert err[0].startswith("vrkit: error: --frames: --frames '500:600' selects no frame of the ")
    assert err[1] == "vrkit: error: SCENE: frames must be positive, got '-2'"
    assert not (tmp_path / "o").exists() and not (tmp_path / "p").exists()


def test_an_output_folder_that_cannot_be_written_is_refused_before_any_work(tmp_path, capsys):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    assert main(["render", "procedural:town=1", "--out", str(a_file)]) == 2
    assert main(["export", "nuscenes", "toy:num_frames=2", "--out", str(a_file / "export")]) == 2
    assert main(["nvs-eval", "--out", str(a_file)]) == 2  # before its fits, which take minutes
    assert main(["render", "procedural:town=1", "--size", "0x36", "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"vrkit: error: --out: {a_file} is a file, not a folder",
        f"vrkit: error: --out: {a_file / 'export'} cannot be made: {a_file} is a file, not a folder",
        f"vrkit: error: --out: {a_file} is a file, not a folder",
        "vrkit: error: --size: expected WIDTHxHEIGHT with positive integers, got '0x36'",  # the flag typed, not --resize
    ]
    assert a_file.read_text() == "mine" and not (tmp_path / "o").exists()


def test_an_operating_system_error_while_writing_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    import vrkit.cli.render as render_cli

    def full_disk(path, data):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(render_cli, "atomic_write_bytes", full_disk)
    stage = write_example_stage(tmp_path / "s.usda")
    out = tmp_path / "o"
    assert main(["render", str(stage), "--frames", "0:1", "--size", "64x36", "--no-lidar", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"vrkit: error: {out / '0000'}") and err[-1].endswith(": No space left on device")
    assert not any(line.startswith("Traceback") for line in err)
