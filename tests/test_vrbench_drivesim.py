"""The vrbench adapter on DRIVE Sim trees written here from a known rig and known cuboids."""

import math
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from vrkit.errors import DataError, UnsupportedRigError
from vrkit.geometry.transforms import OPENCV_TO_EGO, rotation_x, rotation_y
from vrkit.recipes import build_plan, load_recipe
from vrkit.rig import PinholeModel
from vrkit.testing import check_dataset_adapter
from vrkit_vrbench import VRBenchAdapter
from vrkit_vrbench.drivesim import DRIVESIM_VIEWPOINTS, RELEASE_TABLE
from vrkit_vrbench.example import DRIVESIM_RIG, write_drivesim_tree

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "paper" / "drivesim_table1.yaml"
SESSION = "5f8f235e-9304-11ed-8a70-6479f09080c1"
D = math.radians


def vp(idx):
    return f"camera_front_wide_120fov_{idx}"


@pytest.fixture
def root(tmp_path):
    return write_drivesim_tree(tmp_path / "ds")


def test_conformance(root):
    check_dataset_adapter(partial(VRBenchAdapter, root=str(root)))


def test_layout_is_detected_and_test_only(root):
    data = VRBenchAdapter(root=root)
    assert data.layout == "drivesim" and data.splits() == ("test",)
    assert sorted(data.viewpoints()) == sorted(vp(i) for i in (0, 2, 3, 7, 10))


def test_pitch_sign_resolved_from_the_driveworks_rig():
    """The release's table adds +5 (idx 7) to the rig's DriveWorks pitch; about the rig's +y
    (left) that tips the optical axis down, as the README says: vrkit pitch -5."""
    assert DRIVESIM_VIEWPOINTS[7] == {"pitch": -5.0} and DRIVESIM_VIEWPOINTS[8] == {"pitch": -10.0}
    assert DRIVESIM_VIEWPOINTS[10] == {"pitch": 5.0} and DRIVESIM_VIEWPOINTS[9] == {"pitch": -10.0, "height": 0.6}
    assert RELEASE_TABLE[2] == (0.0, 0.0, 1.5) and DRIVESIM_VIEWPOINTS[6] == {"height": 0.8}


def test_calibration_of_every_viewpoint(root):
    rigs = VRBenchAdapter(root=root).viewpoints()
    nominal_pitch = DRIVESIM_RIG["roll-pitch-yaw"][1]  # DriveWorks degrees: the source looks 1 degree down
    t = np.array(DRIVESIM_RIG["t"])
    expected = {0: (-nominal_pitch, 0, 0), 2: (-nominal_pitch, 0, 1.5), 3: (-nominal_pitch, 0.2, 0),
                7: (-nominal_pitch - 5, 0, 0), 10: (-nominal_pitch + 5, 0, 0)}
    f = 24 / math.tan(D(25))  # 48 px wide, 50 degrees
    for idx, (pitch, dz, dx) in expected.items():
        cam = rigs[vp(idx)].cameras[0]
        p = D(pitch)
        np.testing.assert_allclose(cam.optical_axis, [math.cos(p), 0, math.sin(p)], atol=1e-12, err_msg=vp(idx))
        np.testing.assert_allclose(cam.position, t + [dx, 0, dz], atol=1e-12)
        assert cam.model == PinholeModel(f, f, 24.0, 13.5)
        want = {k: (D(v) if k == "pitch" else v) for k, v in DRIVESIM_VIEWPOINTS[idx].items()}
        assert set(rigs[vp(idx)].deltas) == set(want)
        for k, v in want.items():
            assert rigs[vp(idx)].deltas[k] == pytest.approx(v, abs=1e-12)
    # With zero roll the table's pitch is a pitch about the camera's own right axis.
    moved = rigs[vp(0)].perturb(pitch=D(-5))
    np.testing.assert_allclose(moved.cameras[0].sensor_to_ego, rigs[vp(7)].cameras[0].sensor_to_ego, atol=1e-12)


def test_rig_rotation_is_driveworks_xyz(tmp_path):
    root = write_drivesim_tree(tmp_path / "r", indices=(0,), rig={"t": [1.0, 0.2, 1.5], "roll-pitch-yaw": [3.0, 2.0, -4.0]})
    cam = VRBenchAdapter(root=root).source_rig().cameras[0]
    from vrkit.geometry.transforms import rotation_z

    R = rotation_z(D(-4.0)) @ rotation_y(D(2.0)) @ rotation_x(D(3.0)) @ OPENCV_TO_EGO
    np.testing.assert_allclose(cam.sensor_to_ego[:3, :3], R, atol=1e-12)


def test_labels_are_filtered_like_the_release(root):
    data = VRBenchAdapter(root=root)
    frames = data.frames("test", data.viewpoints()[vp(7)])
    assert len(frames) == 2
    for k in range(2):
        b = frames[k].boxes
        # Kept: the automobile with occlusion 0.2; dropped: occlusion 0.8 and the pedestrian.
        assert b.category == ("vehicle.car",)
        np.testing.assert_allclose(b.center.numpy(), [[12.0 + k, 1.5, 0.8]])
        np.testing.assert_allclose(b.size.numpy(), [[4.5, 1.9, 1.6]])
        assert float(b.yaw[0]) == pytest.approx(D(10.0))
        assert float(b.visibility[0]) == pytest.approx(0.8)
    assert len(VRBenchAdapter(root=root, max_occlusion=0.9).frames("test")[0].boxes) == 2
    axes = VRBenchAdapter(root=root, orientation="axes").frames("test")[0].boxes
    np.testing.assert_allclose(axes.rotation[0].numpy(), rotation_x(D(10.0)), atol=1e-12)  # x read as roll


def test_bev_cells(root):
    from vrkit.data.bev import BEVGrid

    data = VRBenchAdapter(root=root)
    grid = BEVGrid()
    bev = data.bev_labels(data.frames("test")[0], grid)[0]
    assert bev[124, 103] == 1 and bev[150, 94] == 0  # the kept car at (12, 1.5); the occluded one at (25, -3)


def test_raw_ftheta_images_are_rectified_to_the_50_degree_pinhole(tmp_path):
    """Raw images whose grey level is ``1 - cos`` of each pixel's ray angle: after rectification,
    every pixel shows that of the pinhole ray through it."""
    root = write_drivesim_tree(tmp_path / "raw", indices=(0, 7), frames=1, size=(96, 54), images="raw")
    data = VRBenchAdapter(root=root)
    frame = data.frames("test")[0]
    cam = frame.rig.cameras[0]
    assert cam.model == PinholeModel(48 / math.tan(D(25)), 48 / math.tan(D(25)), 48.0, 27.0)
    rays = cam.model.unproject(cam.pixel_grid(torch.float64))
    grey = 1 - torch.cos(torch.atan2(rays[..., :2].norm(dim=-1), rays[..., 2]))
    valid = frame.valid[0, 0]
    assert valid.all()  # 50 degrees lie well inside the 120-degree lens
    err = (frame.images[0, 0].double() - grey).abs()
    assert float(err.max()) < 5e-4
    assert float(grey.max() - grey.min()) > 0.05  # the check is not vacuous


def test_recipe_validates_and_its_targets_match_the_data(tmp_path):
    root = write_drivesim_tree(tmp_path / "ds", indices=(0, 2, 3, 6, 7, 8, 10), frames=1, size=(16, 9))
    recipe = load_recipe(RECIPE, [f"data.options.root={tmp_path}", f"data.test.options.root={root}"])
    # Real-to-sim: the source model trains on nuScenes-format data; every test set is DRIVE Sim's.
    plan = build_plan(recipe)
    adapters = {s.id: s.inputs["adapter"].name for s in plan.of_kind("prepare")}
    assert adapters.pop("prepare/source/train") == "nuscenes"
    assert adapters.pop("prepare/source/test_train_data") == "nuscenes"
    assert set(adapters.values()) == {"vrbench"} and len(adapters) == 7
    # A model trained elsewhere is evaluated without training data.
    ckpt = tmp_path / "cvt.pt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, ckpt)  # opened at plan time: it must be torch weights
    evaluate = load_recipe(RECIPE, [f"data.test.options.root={root}", f"model.checkpoint={ckpt}", "train.max_steps=0",
                                    "experiments=[{kind: source}, {kind: source_star}]"])
    assert not any(s.id == "prepare/source/train" for s in build_plan(evaluate))
    data = VRBenchAdapter(root=root)
    assert data.resolve_rig(recipe.source_rig) is data.source_rig()
    assert [data.resolve_rig(t).name for t in recipe.targets] == [vp(i) for i in (8, 7, 10, 2, 3, 6)]
    with pytest.raises(UnsupportedRigError, match=r"pitch\+5.*has pitch-5"):
        data.resolve_rig(data.source_rig().perturb(pitch=D(5), name=vp(7)))


def test_frame_with_no_labels(tmp_path):
    root = write_drivesim_tree(tmp_path / "ds", indices=(0,), frames=3, missing_labels=(1,))
    with pytest.raises(DataError) as err:
        VRBenchAdapter(root=root).frames("test")
    text = str(err.value)
    assert "\n" not in text and f"features/{SESSION}/{vp(0)}/00001.json: no labels for frame 00001.jpeg" in text
    skipped = VRBenchAdapter(root=root, missing_labels="skip").frames("test")
    assert [f.token[-5:] for f in skipped] == ["00000", "00002"]
    assert len(VRBenchAdapter(root=root, missing_labels="empty").frames("test")[1].boxes) == 0


def test_bad_folders_and_files(tmp_path):
    root = write_drivesim_tree(tmp_path / "a", indices=(0,), frames=1)
    (root / "frames" / SESSION / "camera_front_wide_120fov_x").mkdir()
    with pytest.raises(DataError, match="folder name 'camera_front_wide_120fov_x' does not parse"):
        VRBenchAdapter(root=root).viewpoints()

    root = write_drivesim_tree(tmp_path / "b", indices=(0, 1), frames=1)
    with pytest.raises(DataError, match="no known viewpoint for 'camera_front_wide_120fov_1'"):
        VRBenchAdapter(root=root).viewpoints()

    root = write_drivesim_tree(tmp_path / "c", indices=(0,), frames=1)
    (root / "sql_template" / "session_rigs" / f"{SESSION}.json").unlink()
    with pytest.raises(DataError, match=rf"session_rigs/{SESSION}.json: file not found"):
        VRBenchAdapter(root=root).viewpoints()

    root = write_drivesim_tree(tmp_path / "d", indices=(0,), frames=1)
    with pytest.raises(DataError, match="rig has no sensor 'camera:rear'"):
        VRBenchAdapter(root=root, sensor="camera:rear").viewpoints()


def test_a_nan_orientation_is_refused_naming_the_label(tmp_path):
    import json
    import warnings

    root = write_drivesim_tree(tmp_path / "nan", indices=(0,), frames=1)
    (path,) = sorted((root / "sql_template" / "features" / SESSION).rglob("00000.json"))
    items = json.loads(path.read_text())
    data = json.loads(items[0]["data"])
    cuboid = next(a["cuboid3d"] for a in data["shape2d"]["attributes"] if a["name"] == "cuboid3d_rig")
    cuboid["orientation"]["x"] = float("nan")
    items[0]["data"] = json.dumps(data)
    path.write_text(json.dumps(items))
    data_set = VRBenchAdapter(root=root)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # refused, not dropped with a RuntimeWarning
        with pytest.raises(DataError, match=r"00000.json: label 0: cuboid3d_rig center, dimensions and orientation must be finite"):
            data_set.frames("test")[0]


def test_a_frame_whose_image_is_missing_is_refused_naming_it(tmp_path):
    root = write_drivesim_tree(tmp_path / "gone", indices=(0,), frames=2)
    (image,) = [p for p in sorted((root / "frames").rglob("*")) if p.is_file() and p.stem == "00001"]
    image.unlink()
    data_set = VRBenchAdapter(root=root)
    with pytest.raises(DataError) as info:
        data_set.frames("test")
    assert str(info.value).startswith(f"{image}: image missing for frame 00001 (")
    assert "00001.json has its labels)" in str(info.value)


def test_a_nan_occlusion_ratio_is_refused_naming_the_label(tmp_path):
    import json

    root = write_drivesim_tree(tmp_path / "nan", indices=(0,), frames=1)
    (path,) = sorted((root / "sql_template" / "features" / SESSION).rglob("00000.json"))
    items = json.loads(path.read_text())
    data = json.loads(items[0]["data"])
    ratio = next(a for a in data["shape2d"]["attributes"] if a["name"] == "occlusion_ratio")
    ratio["numerical"] = float("nan")
    items[0]["data"] = json.dumps(data)
    path.write_text(json.dumps(items))
    with pytest.raises(DataError, match=r"00000.json: label 0: occlusion_ratio is nan; expected a number in \[0, 1\]"):
        VRBenchAdapter(root=root).frames("test")[0]
