"""The vrbench adapter on CARLA trees written here from known boxes and calibrations."""

import json
import math
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from vrkit.data.bev import BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.errors import DataError, UnsupportedRigError
from vrkit.geometry.transforms import OPENCV_TO_EGO, rotation_x, rotation_z
from vrkit.recipes import load_recipe
from vrkit.testing import check_dataset_adapter
from vrkit_vrbench import VRBenchAdapter, released_bev
from vrkit_vrbench import carla as carla_mod
from vrkit_vrbench.example import CARLA_CALIB, example_boxes, write_carla_tree

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "paper" / "carla_sweeps.yaml"
D = math.radians


@pytest.fixture
def root(tmp_path):
    return write_carla_tree(tmp_path / "carla", viewpoints=("pitch0", "pitch-4", "yaw16", "height15",
                                                            "pitch_height-8_12", "pitch_yaw-8_12"))


def _axis(pitch_deg, yaw_deg):
    """Unit optical axis of a camera turned by vrkit yaw (+ left) and pitch (+ up)."""
    p, y = D(pitch_deg), D(yaw_deg)
    return np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), math.sin(p)])


def test_conformance(root):
    check_dataset_adapter(partial(VRBenchAdapter, root=str(root)))


def test_calibration_of_every_viewpoint(root):
    rigs = VRBenchAdapter(root=root).viewpoints()
    assert sorted(rigs) == sorted(["pitch0", "pitch-4", "yaw16", "height15", "pitch_height-8_12", "pitch_yaw-8_12"])
    # nusccalib trans is in CARLA axes (y right): the camera sits at ego y = +0.016.
    base = np.array([1.70, 0.016, 1.51])
    expected = {  # name: (vrkit pitch, vrkit yaw, height change m)
        "pitch0": (0, 0, 0.0),
        "pitch-4": (-4, 0, 0.0),
        "yaw16": (0, -16, 0.0),  # CARLA yaw + turns right
        "height15": (0, 0, 15 * 0.0254),
        "pitch_height-8_12": (-8, 0, 12 * 0.0254),
        "pitch_yaw-8_12": (-8, -12, 0.0),
    }
    f = 32 / (2 * math.tan(D(CARLA_CALIB["fov"]) / 2))
    for name, (pitch, yaw, dz) in expected.items():
        cam = rigs[name].cameras[0]
        np.testing.assert_allclose(cam.optical_axis, _axis(pitch, yaw), atol=1e-12, err_msg=name)
        np.testing.assert_allclose(cam.position, base + [0, 0, dz], atol=1e-12, err_msg=name)
        np.testing.assert_allclose(cam.intrinsics, [[f, 0, 15.5], [0, f, 11.5], [0, 0, 1]], atol=1e-9)
        want = {k: v for k, v in (("yaw", D(yaw)), ("pitch", D(pitch)), ("height", dz)) if v}
        assert rigs[name].deltas.keys() == want.keys(), name
        for k, v in want.items():
            assert rigs[name].deltas[k] == pytest.approx(v, abs=1e-12), (name, k)


def test_pitch_and_yaw_together_compose(root):
    """The released loader rebuilt the rotation from pitch alone when pitch != 0; vrkit keeps yaw."""
    rigs = VRBenchAdapter(root=root).viewpoints()
    cam = rigs["pitch_yaw-8_12"].cameras[0]
    R = rotation_z(D(-12)) @ OPENCV_TO_EGO @ rotation_x(D(-8))
    np.testing.assert_allclose(cam.sensor_to_ego[:3, :3], R, atol=1e-12)
    # The same as perturbing the source rig by the deltas, about the camera's own centre.
    moved = rigs["pitch0"].perturb(yaw=D(-12), pitch=D(-8))
    np.testing.assert_allclose(moved.cameras[0].sensor_to_ego, cam.sensor_to_ego, atol=1e-12)


def test_pitch_sign_and_height_unit_are_read_from_the_data(tmp_path):
    """Release-like data (info.json pitch has the folder name's sign, height in metres) and the
    alternatives: the camera follows info.json; the report says what was found."""
    names = ("pitch0", "pitch-4", "height15")
    release = VRBenchAdapter(root=write_carla_tree(tmp_path / "a", viewpoints=names))
    assert release.conventions()["pitch_sign"] == 1 and release.conventions()["info_height_unit"] == "m"
    assert release.viewpoints()["pitch-4"].cameras[0].optical_axis[2] == pytest.approx(-math.sin(D(4)))  # looks down

    inches = VRBenchAdapter(root=write_carla_tree(tmp_path / "b", viewpoints=names, info_height="inch"))
    assert inches.conventions()["info_height_unit"] == "inch"
    assert inches.viewpoints()["height15"].cameras[0].position[2] == pytest.approx(1.51 + 0.381)

    flipped = VRBenchAdapter(root=write_carla_tree(tmp_path / "c", viewpoints=names, pitch_sign=-1))
    assert flipped.conventions()["pitch_sign"] == -1
    assert flipped.viewpoints()["pitch-4"].cameras[0].optical_axis[2] == pytest.approx(math.sin(D(4)))  # info.json wins
    assert flipped.viewpoints()["pitch-4"].deltas["pitch"] == pytest.approx(D(4))


def test_without_cam_adjust_the_folder_name_is_read_as_the_readme_says(tmp_path):
    root = write_carla_tree(tmp_path / "n", viewpoints=("pitch0", "pitch-4", "height15"), cam_adjust=False)
    rigs = VRBenchAdapter(root=root).viewpoints()
    assert rigs["pitch-4"].deltas == {"pitch": pytest.approx(D(-4))}
    assert rigs["height15"].cameras[0].position[2] == pytest.approx(1.51 + 0.381)


def test_contradicting_folders_and_bad_heights_are_refused(tmp_path):
    root = write_carla_tree(tmp_path / "mixed", viewpoints=("pitch0", "pitch-4", "pitch8"))
    for info in (root / "pitch8").rglob("info.json"):
        data = json.loads(info.read_text())
        data["cam_adjust"]["CAM_FRONT"]["pitch"] = -8.0
        info.write_text(json.dumps(data))
    with pytest.raises(DataError, match="folders disagree on the pitch convention"):
        VRBenchAdapter(root=root).viewpoints()

    # One episode contradicting its viewpoint's other episodes is caught when its frames are listed.
    root = write_carla_tree(tmp_path / "episode", viewpoints=("pitch0", "pitch-4"))
    info = next((root / "pitch-4").rglob("town05/ep0/info.json"))
    data = json.loads(info.read_text())
    data["cam_adjust"]["CAM_FRONT"]["pitch"] = 4.0
    info.write_text(json.dumps(data))
    adapter = VRBenchAdapter(root=root)
    assert len(adapter.frames("train", adapter.viewpoints()["pitch-4"])) == 3
    with pytest.raises(DataError, match=r"town05/ep0/info.json: its pitch convention \(-1\) differs"):
        adapter.frames("test", adapter.viewpoints()["pitch-4"])

    root = write_carla_tree(tmp_path / "height", viewpoints=("pitch0", "height15"))
    for info in (root / "height15").rglob("info.json"):
        data = json.loads(info.read_text())
        data["cam_adjust"]["CAM_FRONT"]["height"] = 7.0
        info.write_text(json.dumps(data))
    with pytest.raises(DataError, match=r"height15.*height is 7.*neither 15 in"):
        VRBenchAdapter(root=root).viewpoints()


def test_boxes_come_back_in_the_ego_frame(root):
    data = VRBenchAdapter(root=root)
    for split in ("train", "test"):
        frames = data.frames(split, data.viewpoints()["yaw16"])
        assert len(frames) == 3
        for k in range(3):
            got, want = frames[k].boxes, example_boxes(k)
            np.testing.assert_allclose(got.center.numpy(), want.center.numpy(), atol=1e-5)
            np.testing.assert_allclose(got.size.numpy(), want.size.numpy(), atol=1e-5)
            np.testing.assert_allclose(got.yaw.numpy(), [0.3, -0.5], atol=1e-5)
            np.testing.assert_allclose(got.rotation.numpy(), want.rotation.numpy(), atol=1e-5)
            assert got.category == ("vehicle.car", "vehicle.car")


def test_box_corners_in_either_handedness_give_a_proper_box():
    box = example_boxes(0).select([True, False])
    corners = box.corners().numpy() * np.array([1.0, -1.0, 1.0])  # vrkit's corner order mirrored: left-handed
    got = carla_mod.boxes_from_corners(corners)
    assert np.linalg.det(got.rotation[0].numpy()) == pytest.approx(1.0)
    np.testing.assert_allclose(got.corners().numpy()[0][np.lexsort(got.corners()[0].numpy().T)],
                               box.corners().numpy()[0][np.lexsort(box.corners()[0].numpy().T)], atol=1e-9)
    skew = corners.copy()
    skew[0, 4, 0] += 0.5
    with pytest.raises(DataError, match="do not form a rectangular box"):
        carla_mod.boxes_from_corners(skew)


def test_released_bev_cells_against_vrkit_cells():
    """The release rounds vertices to cell indices and fills with the boundary: 9 x 5 cells for a
    4 m x 2 m box whose edges lie on cell edges, where vrkit's cell-centre rule gives 8 x 4."""
    grid = BEVGrid(x=(0.0, 50.0), y=(-25.0, 25.0), resolution=0.5)
    box = Boxes3D.from_yaw([[12.0, 0.0, 0.8]], [[4.0, 2.0, 1.6]], [0.0], ["vehicle.car"])
    released = released_bev(box, grid)[0]
    assert set(map(tuple, torch.nonzero(released).tolist())) == {(i, j) for i in range(20, 29) for j in range(48, 53)}
    ours = grid.rasterize(box)[0]
    assert set(map(tuple, torch.nonzero(ours).tolist())) == {(i, j) for i in range(20, 28) for j in range(48, 52)}


def test_bev_cells_of_a_frame(root):
    data = VRBenchAdapter(root=root)
    grid = BEVGrid(x=(-50.0, 50.0), y=(-50.0, 50.0), resolution=0.5)
    frame = data.frames("test")[2]
    bev = data.bev_labels(frame, grid)[0]
    # The car's centre (12, 2) is in cell (124, 104); a cell 5 m left of it is empty.
    assert bev[124, 104] == 1 and bev[124, 114] == 0
    assert bev[140, 90] == 1  # the truck at (20, -5)
    assert abs(int(bev.sum()) - int(grid.rasterize(frame.boxes)[0].sum())) < 60


def test_frames_images_neighbours_and_limits(root):
    import cv2

    data = VRBenchAdapter(root=root, max_frames={"test": 2})
    frames = data.frames("test", data.viewpoints()["pitch-4"])
    assert len(frames) == 2 and len(data.frames("train")) == 3
    f = frames[1]
    png = next((root / "pitch-4").rglob("town05/ep0/0001_00.png"))
    want = torch.from_numpy(cv2.imread(str(png))[..., ::-1].copy()).permute(2, 0, 1).float() / 255
    assert torch.equal(f.images[0], want)
    assert f.neighbours == {-1: 0} and frames[0].neighbours == {1: 1}
    assert f.rig == data.viewpoints()["pitch-4"] and f.token.endswith("town05/ep0/0001")


def test_recipe_rigs_are_matched_by_name_and_deltas(root):
    data = VRBenchAdapter(root=root)
    source = data.source_rig()
    approx = source.renamed("x").perturb(pitch=D(-4), name="pitch-4")  # a recipe-style rig
    assert data.frames("test", approx)[0].rig == data.viewpoints()["pitch-4"]
    with pytest.raises(UnsupportedRigError, match=r"deltas yaw\+16.*has yaw-16"):
        data.frames("test", source.perturb(yaw=D(16), name="yaw16"))
    with pytest.raises(UnsupportedRigError, match=r"no viewpoint folder named 'pitch\+3'"):
        data.frames("test", source.perturb(pitch=D(3), name="pitch+3"))


def test_paper_recipe_validates_and_its_targets_match_the_data(tmp_path):
    recipe = load_recipe(RECIPE, [f"data.options.root={tmp_path}"])
    assert len(recipe.targets) == 35
    names = ["pitch0", *recipe.target_names]
    root = write_carla_tree(tmp_path / "all", viewpoints=names, towns=("town05",), frames=1, size=(8, 8))
    data = VRBenchAdapter(root=root)
    assert sorted(data.viewpoints()) == sorted(names)
    assert data.resolve_rig(recipe.source_rig).name == "pitch0"
    for target in recipe.targets:
        assert data.resolve_rig(target) is data.viewpoints()[target.name]


def test_large_info_json_is_scanned_not_parsed(root, monkeypatch):
    info = next((root / "pitch-4").rglob("info.json"))
    whole = carla_mod.read_calibration(info)
    monkeypatch.setattr(carla_mod, "SCAN_BYTES", 0)
    assert carla_mod.read_calibration(info) == whole == ("scene-0061", {"CAM_FRONT": {"fov": 0.0, "yaw": 0.0, "pitch": -4.0, "height": 0.0}})


def _one_line(err):
    text = str(err.value)
    assert "\n" not in text
    return text


def test_missing_info_json(tmp_path):
    root = write_carla_tree(tmp_path / "c", viewpoints=("pitch0", "pitch-4"))
    next((root / "pitch-4").rglob("town03/ep0/info.json")).unlink()
    with pytest.raises(DataError) as err:
        VRBenchAdapter(root=root).viewpoints()
    assert "pitch-4/home/carla/town03/ep0: missing info.json" in _one_line(err)


def test_folder_name_that_does_not_parse(tmp_path):
    root = write_carla_tree(tmp_path / "c", viewpoints=("pitch0",))
    (root / "tilted_view").mkdir()
    with pytest.raises(DataError) as err:
        VRBenchAdapter(root=root).viewpoints()
    assert "folder name 'tilted_view' does not parse" in _one_line(err)
    with pytest.raises(DataError, match="2 names, 1 values"):
        carla_mod.parse_viewpoint_name("pitch_height-8")


def test_frame_with_no_labels(tmp_path):
    root = write_carla_tree(tmp_path / "c", viewpoints=("pitch0",), missing_labels=(1,))
    data = VRBenchAdapter(root=root)
    frames = data.frames("test")
    assert len(frames[0].boxes) == 2
    with pytest.raises(DataError) as err:
        frames[1]
    assert "no boxes entry for frame 0001 (0001_00.png); pass missing_labels: skip" in _one_line(err)
    skipped = VRBenchAdapter(root=root, missing_labels="skip").frames("test")
    assert [f.token[-4:] for f in skipped] == ["0000", "0002"]
    assert skipped[0].neighbours == {} and skipped[1].neighbours == {}
    assert len(VRBenchAdapter(root=root, missing_labels="empty").frames("test")[1].boxes) == 0


def test_missing_calibration_file(tmp_path):
    root = write_carla_tree(tmp_path / "c", viewpoints=("pitch0",))
    (root / "nusccalib.json").unlink()
    with pytest.raises(DataError, match="nusccalib.json not found"):
        VRBenchAdapter(root=root).source_rig()


def test_paper_recipe_runs_source_and_oracles_on_a_tiny_tree(tmp_path, one_torch_thread):
    """carla_sweeps end to end: oracles train on each viewpoint's own Town03 frames, with the
    calibration of the data (not the preset the recipe names the viewpoint with)."""
    from vrkit.recipes import build_plan
    from vrkit.runner import execute, stage_folders
    from vrkit.prepared import load_prepared

    root = write_carla_tree(tmp_path / "carla", viewpoints=("pitch0", "pitch-4", "height15"), frames=2, size=(32, 24))
    recipe = load_recipe(RECIPE, [
        f"data.options.root={root}", "rigs.targets=[{name: pitch-4, perturb: {pitch: -4}}, {name: height15, perturb: {height: 0.381}}]",
        "model.options={stride: 8, depth: [2.0, 18.0, 4.0], channels: 8, bev_channels: 8}", "train.image_size=[32, 24]",
        "train.max_steps=2", "train.batch_size=2", "train.augment=false", "trainer.enable_progress_bar=false",
        "trainer.accelerator=cpu", "outputs.plots=false", "outputs.html=false"])
    assert recipe.data.adapter.options["bev"] == "released"  # the paper's numbers are on the release's masks
    plan = build_plan(recipe)
    assert {"train/oracle/pitch-4", "train/oracle/height15"} <= set(plan.ids)
    execute(plan, recipe, tmp_path / "out", quiet=True)
    folders = stage_folders(plan, tmp_path / "out")
    data = VRBenchAdapter(root=root, bev="released")
    prepared = load_prepared(folders["prepare/source/test"])
    frame = data.frames("test", data.source_rig())[0]
    assert torch.equal(prepared["bev"][0].bool(), data.bev_labels(frame, recipe.grid).bool())  # scored on those
    for name in ("pitch-4", "height15"):
        prepared = load_prepared(folders[f"prepare/{name}/train"])
        cam = data.viewpoints()[name].cameras[0]
        exact = torch.as_tensor(np.asarray(cam.sensor_to_ego))
        assert torch.allclose(prepared["extrinsics"][0, 0], exact.to(torch.float64), atol=1e-9), name
        # The data's square-pixel intrinsics, not the recipe's preset rescaled (fy would be 33.8).
        assert torch.allclose(prepared["intrinsics"][0, 0], torch.as_tensor(np.asarray(cam.intrinsics)), atol=1e-6), name
    rows = json.loads((tmp_path / "out" / "results.json").read_text())["results"]
    assert {(r["kind"], r["rig"]) for r in rows} == {("source", "source"), ("source", "pitch-4"), ("source", "height15"),
                                                   ("oracle", "pitch-4"), ("oracle", "height15")}


def test_a_non_finite_box_names_the_file_and_the_frame(tmp_path):
    root = write_carla_tree(tmp_path / "nan", viewpoints=("pitch0",), frames=2)
    (info,) = sorted(root.rglob("town03/**/info.json"))
    data = json.loads(info.read_text())
    boxes = data["boxes"]
    frame = next(k for k, v in (enumerate(boxes) if isinstance(boxes, list) else boxes.items()) if v)
    boxes[frame][0][0][0] = float("nan")  # json writes NaN, as numpy-made files do
    info.write_text(json.dumps(data))
    with pytest.raises(DataError, match=rf"info.json: boxes\[{frame}\]: box 0 has a non-finite corner; expected numbers"):
        carla_mod.read_boxes(info)


def test_a_frame_whose_image_is_missing_is_refused_naming_it(tmp_path):
    root = write_carla_tree(tmp_path / "gone", viewpoints=("pitch0",), frames=3)
    image = next(p for p in sorted((root / "pitch0").rglob("0001_00.*")) if "town05" in p.parts)  # a test town
    image.unlink()
    with pytest.raises(DataError) as info:
        VRBenchAdapter(root=root).frames("test")
    assert str(info.value).startswith(f"{image.with_suffix('.jpg')}: image missing for frame 1 (")
    assert "info.json has its boxes)" in str(info.value)
