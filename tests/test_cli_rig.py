"""``vrkit rig show`` run in-process through vrkit.cli.main.main."""

import json
import math

import pytest

import vrkit.cli.main as cli
from vrkit.rig import load_rig, preset


@pytest.fixture
def main(monkeypatch):
    # Only the rig command: other sub-commands are written in parallel and may not import yet.
    assert "rig" in cli.COMMANDS
    monkeypatch.setattr(cli, "COMMANDS", {"rig": "rig"})
    return cli.main


def run_json(main, capsys, *args):
    assert main(["rig", "show", *args, "--json"]) == 0
    out = capsys.readouterr().out
    return json.loads(out)


def test_json_schema(main, capsys):
    data = run_json(main, capsys, "nuscenes_6cam")
    assert data["name"] == "nuscenes_6cam" and len(data["cameras"]) == 6
    cam = data["cameras"][1]
    assert set(cam) == {"name", "model", "width", "height", "intrinsics", "sensor_to_ego"}
    assert cam["name"] == "CAM_FRONT" and cam["model"] == "pinhole" and (cam["width"], cam["height"]) == (1600, 900)
    assert cam["intrinsics"][0][0] == pytest.approx(1266.417) and cam["intrinsics"][2] == [0.0, 0.0, 1.0]
    assert len(cam["sensor_to_ego"]) == 4 and cam["sensor_to_ego"][3] == [0.0, 0.0, 0.0, 1.0]


def test_pitch_up_and_height(main, capsys):
    base = run_json(main, capsys, "nuscenes_front")["cameras"][0]["sensor_to_ego"]
    data = run_json(main, capsys, "nuscenes_front", "--perturb", "pitch=10,height=0.5")
    assert data["name"] == "nuscenes_front@pitch+10_height+0.50"
    pose = data["cameras"][0]["sensor_to_ego"]
    assert pose[2][2] == pytest.approx(math.sin(math.radians(10)))  # optical axis above the horizon
    assert pose[2][3] == pytest.approx(base[2][3] + 0.5)


def test_ftheta_intrinsics_and_file_input(main, capsys, tmp_path):
    path = preset("drivesim_ftheta_front").save(tmp_path / "wide.yaml")
    cam = run_json(main, capsys, str(path))["cameras"][0]
    assert cam["model"] == "ftheta"
    assert set(cam["intrinsics"]) == {"cx", "cy", "bw_poly", "max_fov_deg"}
    assert cam["intrinsics"]["max_fov_deg"] == pytest.approx(120.0)


@pytest.mark.parametrize("name", ["nuscenes_6cam", "drivesim_ftheta_front"])
def test_what_json_prints_is_a_rig_file(main, capsys, tmp_path, name):
    # The 3x3 K and 4x4 pose of a pinhole, an f-theta polynomial whose small coefficients JSON
    # writes as 1e-08 (a string to YAML 1.1): saved as printed, the file is the same rig.
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(run_json(main, capsys, name)))
    assert run_json(main, capsys, str(path)) == run_json(main, capsys, name)
    back, rig = load_rig(str(path)), preset(name)
    for a, b in zip(back.cameras, rig.cameras):
        assert a.model == b.model and a.sensor_to_ego == pytest.approx(b.sensor_to_ego, abs=1e-12)


def test_a_skewed_intrinsic_matrix_is_refused(main, capsys, tmp_path):
    data = run_json(main, capsys, "nuscenes_front")
    data["cameras"][0]["intrinsics"][0][1] = 0.5
    path = tmp_path / "skewed.json"
    path.write_text(json.dumps(data))
    assert main(["rig", "show", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"vrkit: error: {path}: cameras[0].intrinsics: expected a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")


def test_table(main, capsys):
    assert main(["rig", "show", "nuscenes_front", "--perturb", "yaw=20,roll=-3"]) == 0
    out = capsys.readouterr().out
    assert "CAM_FRONT" in out and "pinhole" in out and "1600x900" in out
    assert "+20.00, +0.00, -3.00" in out  # yaw, pitch, roll of the optical axis in degrees


def test_list(main, capsys):
    assert main(["rig", "list"]) == 0
    assert "nuscenes_6cam" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, message",
    [
        (["nuscenes_front", "--perturb", "pich=10"], "unknown perturbation 'pich' (did you mean 'pitch'?)"),
        (["nuscenes_front", "--perturb", "pitch=up"], "pitch: expected a number"),
        (["nuscenes_front", "--perturb", "pitch"], "expected NAME=VALUE"),
        (["nuscenes_front", "--resize", "big"], "--resize: expected WIDTHxHEIGHT"),
        (["nuscenes_frnt"], "did you mean 'nuscenes_front'"),
    ],
)
def test_bad_input_exits_2_with_one_line(main, capsys, args, message):
    assert main(["rig", "show", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vrkit: error: ") and message in lines[0]
