"""``vrkit nvs-eval``: metrics with known answers and a tiny end-to-end run."""

import json
import math

import pytest
import torch

from vrkit.cli.main import main
from vrkit.cli.nvs_eval import METHODS, nvs_metrics


def test_metrics_known_answers():
    truth = torch.rand(1, 3, 16, 24)
    valid = torch.ones(1, 1, 16, 24, dtype=torch.bool)
    same = nvs_metrics(truth, truth, valid)
    assert same["l1"] == 0 and same["psnr"] == pytest.approx(100.0) and same["ssim"] == pytest.approx(1.0, abs=1e-4)
    assert math.isnan(same["depth_l1"]) and same["coverage"] == 1.0
    shifted = nvs_metrics((truth + 0.1).clamp(max=2), truth, valid)
    assert shifted["l1"] == pytest.approx(0.1, abs=1e-5) and shifted["psnr"] == pytest.approx(20.0, abs=1e-3)
    # Only valid pixels count: garbage in the invalid half changes nothing but coverage.
    half = valid.clone()
    half[..., 8:, :] = False
    bad = truth.clone()
    bad[..., 8:, :] = 0
    m = nvs_metrics(bad, truth, half, torch.full((1, 1, 16, 24), 5.0), torch.full((1, 1, 16, 24), 4.0))
    assert m["l1"] == 0 and m["coverage"] == 0.5 and m["depth_l1"] == pytest.approx(1.0)
    assert math.isnan(m["focus_psnr"])


def test_focus_psnr_scores_only_the_focus_pixels_that_are_valid():
    truth = torch.rand(1, 3, 16, 24) * 0.8
    focus = torch.zeros(1, 1, 16, 24, dtype=torch.bool)
    focus[..., :4, :] = True  # the "vehicles"
    pred = truth.clone()
    pred[..., :4, :] += 0.1  # off by 0.1 there, exact elsewhere
    valid = torch.ones(1, 1, 16, 24, dtype=torch.bool)
    m = nvs_metrics(pred, truth, valid, focus=focus)
    assert m["focus_psnr"] == pytest.approx(20.0, abs=1e-3) and m["psnr"] == pytest.approx(26.02, abs=0.01)
    valid[..., :2, :] = False
    pred[..., 2:4, :] = truth[..., 2:4, :]  # the valid half of the focus is exact
    assert nvs_metrics(pred, truth, valid, focus=focus)["focus_psnr"] == pytest.approx(100.0)
    assert math.isnan(nvs_metrics(pred, truth, valid, focus=torch.zeros_like(focus))["focus_psnr"])


def test_vehicle_ids_follow_the_class_table():
    from vrkit.cli.nvs_eval import vehicle_ids
    from vrkit_procedural import CLASS_TABLE

    ids = vehicle_ids(CLASS_TABLE)
    assert [CLASS_TABLE[i - 1] for i in ids] == ["vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.construction"]
    assert vehicle_ids(()) == ()
    from vrkit_worldsheet.synthesizer import BUILTIN_VEHICLE_IDS

    assert ids == BUILTIN_VEHICLE_IDS  # the lidar mask of near vehicles means the same classes


def test_paper_rows_are_offered():
    assert list(METHODS) == ["identity", "homography", "ws", "ws+ssim+ml+am", "ws+ssim+ml+am+ls", "mesh"]
    assert METHODS["ws"][1] == {"ssim": False, "min_loss": False, "automask": False, "lidar": False}
    assert all(METHODS["ws+ssim+ml+am+ls"][1].values())


def test_cli_writes_table_and_grid(tmp_path, capsys):
    out = tmp_path / "nvs"
    rc = main(["nvs-eval", "--out", str(out), "--size", "48x24", "--train-scenes", "1", "--test-scenes", "1",
               "--frames-per-scene", "2", "--test-frames", "1", "--targets", "height=0.5;pitch=-5",
               "--methods", "identity,homography,mesh", "--option", "blocks=1", "--option", "lidar_azimuth_steps=64",
               "--option", "moving_vehicles=2", "--option", "pedestrians=1"])
    assert rc == 0
    res = json.loads((out / "nvs_results.json").read_text())["results"]
    assert set(res) == {"identity", "homography", "mesh"} and set(res["mesh"]) == {"height=0.5", "pitch=-5"}
    # A camera moved up sees the scene differently: re-rendering beats doing nothing.
    assert res["mesh"]["height=0.5"]["psnr"] > res["identity"]["height=0.5"]["psnr"]
    assert (out / "nvs_grid.png").stat().st_size > 1000 and (out / "nvs_depth.png").stat().st_size > 500
    table = (out / "nvs_table.md").read_text()
    assert "| mesh |" in table and "Vehicle PSNR (dB) per target:" in table
    assert any(not math.isnan(v["focus_psnr"]) for v in res["mesh"].values())  # the built-in world has cars in view


def test_cli_refuses_unknown_method(tmp_path, capsys):
    assert main(["nvs-eval", "--out", str(tmp_path), "--methods", "identity,nerf"]) == 2
    assert "unknown method 'nerf'" in capsys.readouterr().err
