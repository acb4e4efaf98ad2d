"""CameraSpec and RigSpec: poses, perturbation signs, resize/crop, YAML round trip, presets, load_rig."""

import math
import pickle

import numpy as np
import pytest
import torch
import yaml

from vrkit.errors import ConfigError, RigError
from vrkit.geometry.transforms import OPENCV_TO_EGO, make_transform, rotation_z
from vrkit.rig import (
    PRESET_NAMES,
    CameraSpec,
    FThetaModel,
    PinholeModel,
    RigSpec,
    level_pose,
    load_rig,
    preset,
)

DEG = math.pi / 180


def front():
    return preset("nuscenes_front").cameras[0]


# -- perturbation signs (DESIGN.md) ---------------------------------------------------------------


def test_pitch_up_raises_optical_axis_above_horizon():
    cam = preset("nuscenes_front").perturb(pitch=10 * DEG).cameras[0]
    assert cam.optical_axis[2] == pytest.approx(math.sin(10 * DEG), abs=1e-12)
    assert cam.optical_axis[0] == pytest.approx(math.cos(10 * DEG), abs=1e-12)
    # The image row of a far point straight ahead at camera height moves DOWN the image (v grows)
    # when the camera looks up.
    far = torch.tensor([[100.0, float(cam.position[1]), float(cam.position[2])]], dtype=torch.float64)
    v_level = front().project_ego(far)[0][0, 1]
    v_up = cam.project_ego(far)[0][0, 1]
    assert v_up > v_level + 100


def test_pitch_keeps_the_centre_fixed_and_is_about_the_camera_right_axis():
    base = front()
    for kw in ({"pitch": 10 * DEG}, {"yaw": 30 * DEG}, {"roll": -7 * DEG}, {"yaw": 90 * DEG, "pitch": 20 * DEG}):
        cam = base.perturbed(**kw)
        assert np.allclose(cam.position, base.position, atol=1e-12)
    # A camera turned 90 degrees left, then pitched: it still looks up (not sideways).
    side = base.perturbed(yaw=90 * DEG, pitch=20 * DEG)
    assert side.optical_axis == pytest.approx([0.0, math.cos(20 * DEG), math.sin(20 * DEG)], abs=1e-12)
    # ... and its right axis stays horizontal (pitch about the camera's own right axis).
    assert side.sensor_to_ego[2, 0] == pytest.approx(0.0, abs=1e-12)


def test_yaw_left_points_to_ego_plus_y():
    cam = front().perturbed(yaw=90 * DEG)
    assert cam.optical_axis == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)


def test_roll_lowers_the_right_side():
    cam = front().perturbed(roll=10 * DEG)
    right_axis = cam.sensor_to_ego[:3, 0]
    assert right_axis[2] == pytest.approx(-math.sin(10 * DEG), abs=1e-12)
    assert cam.optical_axis == pytest.approx(front().optical_axis, abs=1e-12)


def test_translations_follow_ego_axes():
    base = front()
    assert base.perturbed(height=0.5).position == pytest.approx(base.position + [0, 0, 0.5])
    assert base.perturbed(depth=0.3).position == pytest.approx(base.position + [0.3, 0, 0])
    assert base.perturbed(lateral=0.2).position == pytest.approx(base.position + [0, 0.2, 0])
    assert np.array_equal(base.perturbed(height=0.5).sensor_to_ego[:3, :3], base.sensor_to_ego[:3, :3])


def test_yaw_pitch_roll_recovers_the_perturbation():
    for y, p, r in [(0.3, -0.2, 0.1), (-2.0, 0.5, -0.4), (3.0, 0.0, 0.25)]:
        cam = front().perturbed(yaw=y, pitch=p, roll=r)
        assert cam.yaw_pitch_roll == pytest.approx((y, p, r), abs=1e-12)


def test_rig_perturb_names_and_accumulates():
    rig = preset("nuscenes_front")
    once = rig.perturb(pitch=10 * DEG)
    assert once.name == "nuscenes_front@pitch+10"
    assert once.deltas == {"pitch": pytest.approx(10 * DEG)}
    twice = once.perturb(height=0.4, pitch=-2.5 * DEG)
    assert twice.name == "nuscenes_front@pitch+7.5_height+0.40"
    assert twice.deltas["pitch"] == pytest.approx(7.5 * DEG) and twice.deltas["height"] == 0.4
    assert rig.perturb(pitch=10 * DEG, name="custom").name == "custom"
    back = once.perturb(pitch=-10 * DEG)
    assert back.deltas == {} and back.name == "nuscenes_front"
    assert np.allclose(back.cameras[0].sensor_to_ego, rig.cameras[0].sensor_to_ego, atol=1e-12)
    with pytest.raises(TypeError, match="read-only"):
        once.deltas["pitch"] = 0.0


def test_six_camera_perturb_applies_to_every_camera():
    rig = preset("nuscenes_6cam").perturb(pitch=5 * DEG, height=0.2)
    base = preset("nuscenes_6cam")
    for cam, ref in zip(rig.cameras, base.cameras):
        assert cam.optical_axis[2] == pytest.approx(math.sin(5 * DEG), abs=1e-12)
        assert cam.position[2] == pytest.approx(ref.position[2] + 0.2)


# -- projection through the pose --------------------------------------------------------------


def test_project_unproject_ego_round_trip_and_visibility():
    cam = preset("nuscenes_6cam").camera("CAM_FRONT_LEFT")
    uv = torch.tensor([[10.0, 20.0], [800.0, 450.0], [1599.0, 899.0]], dtype=torch.float64)
    depth = torch.tensor([5.0, 12.0, 30.0], dtype=torch.float64)
    pts = cam.unproject_ego(uv, depth)
    uv2, depth2, visible = cam.project_ego(pts)
    assert torch.allclose(uv2, uv, atol=1e-9) and torch.allclose(depth2, depth)
    assert visible.all()
    # Mirrored through the optical centre, the same points are behind the camera.
    behind = 2 * torch.as_tensor(cam.position) - pts
    assert not cam.project_ego(behind)[2].any()
    # Inside-the-image test uses pixel edges at -0.5 and W - 0.5.
    edge = cam.unproject_ego(torch.tensor([[-0.6, 100.0], [-0.4, 100.0], [1599.4, 100.0], [1599.6, 100.0]]), torch.full((4,), 10.0))
    assert cam.project_ego(edge)[2].tolist() == [False, True, True, False]


def test_known_point_projects_to_principal_point():
    cam = front()
    ahead = torch.tensor(cam.position + 20 * cam.optical_axis, dtype=torch.float32)
    uv, depth, visible = cam.project_ego(ahead)
    assert uv.tolist() == pytest.approx([cam.model.cx, cam.model.cy], abs=1e-3)
    assert depth.item() == pytest.approx(20.0) and bool(visible)
    assert uv.dtype == torch.float32


def test_rays_and_pixel_grid():
    cam = front().resized(16, 9)
    grid = cam.pixel_grid()
    assert grid.shape == (9, 16, 2) and grid[2, 5].tolist() == [5.0, 2.0]
    origins, dirs = cam.rays_ego(grid)
    assert origins.shape == dirs.shape == (9, 16, 3)
    assert torch.allclose(origins[0, 0], torch.tensor(cam.position, dtype=torch.float32))
    assert torch.allclose(dirs.norm(dim=-1), torch.ones(9, 16))
    # Points along each ray project back to their pixel.
    uv = cam.project_ego(origins + 7.0 * dirs)[0]
    assert torch.allclose(uv, grid, atol=1e-3)


def test_resize_and_crop_move_projections():
    cam = front()
    pts = torch.tensor([[15.0, 2.0, 1.0], [30.0, -4.0, 2.5]], dtype=torch.float64)
    uv = cam.project_ego(pts)[0]
    small = cam.resized(400, 225)  # factor 1/4 both ways
    assert (small.width, small.height) == (400, 225)
    assert torch.allclose(small.project_ego(pts)[0], (uv + 0.5) / 4 - 0.5, atol=1e-9)
    assert small.intrinsics[0, 0] == pytest.approx(1266.417 / 4)
    crop = cam.cropped(100, 50, 800, 600)
    assert (crop.width, crop.height) == (800, 600)
    assert torch.allclose(crop.project_ego(pts)[0], uv - torch.tensor([100.0, 50.0], dtype=torch.float64))
    # Non-uniform resize is fine for a pinhole (LSS-style 352x128 inputs).
    lss = cam.resized(352, 128)
    assert lss.intrinsics[0, 0] == pytest.approx(1266.417 * 352 / 1600)
    assert lss.intrinsics[1, 1] == pytest.approx(1266.417 * 128 / 900)


def test_ftheta_camera_resize_rules_and_no_intrinsics():
    cam = preset("drivesim_ftheta_front").cameras[0]
    with pytest.raises(RigError, match="rectify it first"):
        _ = cam.intrinsics
    half = cam.resized(960, 540)
    pts = torch.tensor([[10.0, 3.0, 2.0]], dtype=torch.float64)
    assert torch.allclose(half.project_ego(pts)[0], (cam.project_ego(pts)[0] + 0.5) / 2 - 0.5, atol=1e-6)
    with pytest.raises(RigError, match="keep its aspect ratio"):
        cam.resized(352, 128)
    mask = cam.fov_mask()
    assert mask.shape == (1080, 1920) and mask[540, 960] and not mask[0, 0]


# -- validation -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"width": 0}, "width must be a positive integer"),
        ({"height": 2.5}, "height must be a positive integer"),
        ({"sensor_to_ego": np.diag([1.0, 1.0, 1.0, 2.0])}, "bottom row"),
        ({"sensor_to_ego": make_transform(np.diag([1.0, 2.0, 1.0]), np.zeros(3))}, "not orthonormal"),
        ({"sensor_to_ego": make_transform(np.diag([1.0, 1.0, -1.0]), np.zeros(3))}, "not orthonormal"),
        ({"sensor_to_ego": make_transform(np.eye(3), np.array([np.nan, 0.0, 0.0]))}, "non-finite"),
        ({"sensor_to_ego": np.eye(3)}, "4x4"),
        ({"model": "pinhole"}, "PinholeModel or FThetaModel"),
    ],
)
def test_camera_validation_names_the_camera(kwargs, message):
    args = {"name": "CAM_X", "width": 10, "height": 10, "model": PinholeModel(5.0, 5.0, 5.0, 5.0), "sensor_to_ego": np.eye(4)}
    args.update(kwargs)
    with pytest.raises(RigError, match=f"camera CAM_X: .*{message}"):
        CameraSpec(**args)


def test_rig_validation():
    cam = front()
    with pytest.raises(RigError, match="at least one camera"):
        RigSpec("empty", ())
    with pytest.raises(RigError, match="repeated: CAM_FRONT"):
        RigSpec("dup", (cam, cam))
    with pytest.raises(RigError, match="unknown delta 'pich'.*'pitch'"):
        RigSpec("bad", (cam,), {"pich": 1.0})
    with pytest.raises(ConfigError, match="no camera 'CAM_FRONTT'.*did you mean 'CAM_FRONT'.*cameras: CAM_FRONT"):
        preset("nuscenes_front").camera("CAM_FRONTT")


def test_unknown_preset_lists_names_and_closest():
    with pytest.raises(ConfigError, match="'nuscenes_frnt'.*did you mean 'nuscenes_front'.*nuscenes_6cam"):
        preset("nuscenes_frnt")


# -- value semantics, tensors, presets ------------------------------------------------------------


def test_equality_hash_pickle():
    a, b = preset("nuscenes_6cam"), preset("nuscenes_6cam")
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    assert a != a.perturb(pitch=1e-3)
    assert a != a.resized(800, 450)
    c = pickle.loads(pickle.dumps(a.perturb(yaw=0.1)))
    assert c == a.perturb(yaw=0.1) and dict(c.deltas) == {"yaw": 0.1}
    assert {front(): 1}[front()] == 1


def test_tensors():
    rig = preset("nuscenes_6cam")
    K = rig.intrinsics_tensor()
    E = rig.extrinsics_tensor(torch.float64)
    assert K.shape == (6, 3, 3) and K.dtype == torch.float32
    assert E.shape == (6, 4, 4) and E.dtype == torch.float64
    assert K[1, 0, 0].item() == pytest.approx(1266.417)
    assert torch.allclose(E[4, :3, 2], torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-12)  # CAM_BACK
    with pytest.raises(RigError, match="rectify"):
        preset("drivesim_ftheta_front").intrinsics_tensor()


def test_presets_match_published_front_camera():
    cam = preset("nuscenes_front").camera("CAM_FRONT")
    assert (cam.width, cam.height) == (1600, 900)
    assert cam.intrinsics.tolist() == [[1266.417, 0.0, 816.267], [0.0, 1266.417, 491.507], [0.0, 0.0, 1.0]]
    assert cam.position == pytest.approx([1.70, 0.016, 1.51], abs=2e-3)
    assert np.array_equal(cam.sensor_to_ego[:3, :3], OPENCV_TO_EGO)
    # Horizontal field of view 64.56 degrees, as the notes say of nuScenes CAM_FRONT.
    assert math.degrees(2 * math.atan(800 / 1266.417)) == pytest.approx(64.56, abs=0.01)
    yaws = {c.name: round(math.degrees(c.yaw_pitch_roll[0])) for c in preset("nuscenes_6cam").cameras}
    assert yaws == {"CAM_FRONT_LEFT": 55, "CAM_FRONT": 0, "CAM_FRONT_RIGHT": -55, "CAM_BACK_LEFT": 110,
                    "CAM_BACK": 180, "CAM_BACK_RIGHT": -110}
    wide = preset("drivesim_ftheta_front").cameras[0]
    assert isinstance(wide.model, FThetaModel) and math.degrees(wide.model.max_fov) == pytest.approx(120.0)
    assert set(PRESET_NAMES) >= {"nuscenes_front", "nuscenes_6cam", "drivesim_ftheta_front"}


# -- YAML -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_yaml_round_trip(tmp_path, name):
    rig = preset(name).perturb(yaw=3 * DEG, pitch=-7 * DEG, roll=1 * DEG, height=0.3)
    path = rig.save(tmp_path / "rig.yaml")
    back = RigSpec.load(path)
    assert back == rig
    for c1, c2 in zip(back.cameras, rig.cameras):
        assert np.allclose(c1.sensor_to_ego, c2.sensor_to_ego, atol=1e-12, rtol=0)
    assert not list(tmp_path.glob(".*tmp"))  # the temporary file was moved into place
    assert yaml.safe_load(path.read_text())["cameras"][0]["sensor_to_ego"]["rotation"][0] > 0


def test_yaml_documented_form_and_matrix_form(tmp_path):
    text = """
name: my_rig
cameras:
  - name: CAM_FRONT
    width: 1600
    height: 900
    model: pinhole
    intrinsics: {fx: 1266.4, fy: 1266.4, cx: 816.3, cy: 491.5}
    sensor_to_ego: {translation: [1.70, 0.0, 1.51], rotation: [0.5, -0.5, 0.5, -0.5]}
  - name: CAM_WIDE
    width: 960
    height: 540
    model: ftheta
    intrinsics: {cx: 479.5, cy: 269.5, bw_poly: [0.0, 0.002, 0.0, 1.0e-9], max_fov_deg: 120}
    sensor_to_ego:
      matrix: [[0, 0, 1, 1.7], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]]
"""
    (tmp_path / "r.yaml").write_text(text)
    rig = RigSpec.load(tmp_path / "r.yaml")
    assert rig.camera_names == ("CAM_FRONT", "CAM_WIDE")
    assert np.allclose(rig.cameras[0].sensor_to_ego[:3, :3], OPENCV_TO_EGO, atol=1e-15)
    assert np.array_equal(rig.cameras[1].sensor_to_ego, level_pose(1.7, 0.0, 1.5))
    assert rig.cameras[1].model.max_fov == pytest.approx(math.radians(120))


@pytest.mark.parametrize(
    "edit, key, message",
    [
        (lambda d: d["cameras"][0]["intrinsics"].update(fx=-5), r"cameras\[0\]\.intrinsics\.fx", "positive"),
        (lambda d: d["cameras"][0]["intrinsics"].update(fx="big"), r"cameras\[0\]\.intrinsics\.fx", "expected a number"),
        (lambda d: d["cameras"][0].update(widht=3), r"cameras\[0\]\.widht", "did you mean 'width'"),
        (lambda d: d["cameras"][0].pop("model"), r"cameras\[0\]", "missing required key 'model'"),
        (lambda d: d["cameras"][0]["sensor_to_ego"].update(translation=[1, 2]), r"cameras\[0\]\.sensor_to_ego\.translation", "expected 3 numbers"),
        (lambda d: d["cameras"][0]["sensor_to_ego"].update(translation=[1, 2, float("inf")]), r"cameras\[0\]\.sensor_to_ego\.translation\[2\]", "finite"),
        (lambda d: d["cameras"][0].update(sensor_to_ego={"matrix": [[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}),
         r"cameras\[0\]\.sensor_to_ego", "not orthonormal"),
        (lambda d: d.update(cameras=[]), "cameras", "non-empty list"),
    ],
)
def test_yaml_errors_name_file_and_key(tmp_path, edit, key, message):
    data = preset("nuscenes_front").to_dict()
    edit(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=f"bad.yaml: {key}: .*{message}") as info:
        RigSpec.load(path)
    assert "\n" not in str(info.value)


def test_yaml_syntax_error_and_missing_file(tmp_path):
    (tmp_path / "broken.yaml").write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="broken.yaml: invalid YAML"):
        RigSpec.load(tmp_path / "broken.yaml")
    with pytest.raises(ConfigError, match="cannot read rig file"):
        RigSpec.load(tmp_path / "nope.yaml")
    (tmp_path / "twice.yaml").write_text("name: a\ncameras:\n  - {name: c, fx: 1, fx: 2}\n")
    with pytest.raises(ConfigError, match=r"twice.yaml: cameras\[0\].fx: given twice in one mapping \(lines 3 and 3\)"):
        RigSpec.load(tmp_path / "twice.yaml")


# -- load_rig -------------------------------------------------------------------------------------


def test_load_rig_forms(tmp_path):
    assert load_rig("nuscenes_front") == preset("nuscenes_front")
    rig = preset("nuscenes_6cam")
    assert load_rig(rig) is rig
    rig.save(tmp_path / "six.yaml")
    assert load_rig(str(tmp_path / "six.yaml")) == rig
    # Relative to the recipe file that names it.
    assert load_rig("six.yaml", file=str(tmp_path / "recipe.yaml")) == rig
    assert load_rig(rig.to_dict()) == rig
    got = load_rig({"preset": "nuscenes_front", "perturb": {"pitch": 10, "height": 0.2}, "resize": [400, 225]})
    want = preset("nuscenes_front").resized(400, 225).perturb(pitch=10 * DEG, height=0.2)
    assert got == want and got.name == "nuscenes_front@pitch+10_height+0.20"
    named = load_rig({"file": "six.yaml", "perturb": {"yaw": -5}, "name": "six_yawed"}, file=str(tmp_path / "r.yaml"))
    assert named.name == "six_yawed" and named.deltas["yaw"] == pytest.approx(-5 * DEG)


@pytest.mark.parametrize(
    "spec, message",
    [
        ("nuscenes_frnt", r"rigs\.source: 'nuscenes_frnt' is neither a rig preset .*did you mean 'nuscenes_front'"),
        ("missing/rig.yaml", r"rigs\.source: rig file not found"),
        ({"preset": "nuscenes_front", "perturb": {"pich": 3}}, r"rigs\.source\.perturb\.pich: unknown perturbation.*'pitch'"),
        ({"preset": "nuscenes_front", "perturb": {"pitch": "up"}}, r"rigs\.source\.perturb\.pitch: expected a number"),
        ({"preset": "nuscenes_front", "resize": [10]}, r"rigs\.source\.resize: expected 2 numbers"),
        ({"preset": "nope"}, r"rigs\.source\.preset: unknown rig preset"),
        ({"preset": "nuscenes_front", "perturbs": {}}, r"rigs\.source\.perturbs: unknown key.*'perturb'"),
        (42, r"rigs\.source: expected a rig preset name, a rig file path or a mapping"),
    ],
)
def test_load_rig_errors(spec, message):
    with pytest.raises(ConfigError, match=f"recipe.yaml: {message}"):
        load_rig(spec, file="recipe.yaml", key="rigs.source")


def test_extrinsics_of_yawed_preset_match_rotation():
    cam = preset("nuscenes_6cam").camera("CAM_FRONT_RIGHT")
    assert np.allclose(cam.sensor_to_ego[:3, :3], rotation_z(-55 * DEG) @ OPENCV_TO_EGO, atol=1e-12)
    assert np.allclose(cam.ego_to_sensor @ cam.sensor_to_ego, np.eye(4), atol=1e-12)


def test_a_camera_below_the_ground_or_tipped_over_is_refused():
    import math

    from vrkit.errors import RigError
    from vrkit.rig import preset

    rig = preset("nuscenes_front")
    with pytest.raises(RigError, match=r"height change -5 m puts camera CAM_FRONT below the ground \(z = -3.49 m in the ego frame\)"):
        rig.perturb(height=-5.0)
    with pytest.raises(RigError, match=r"pitch change of \+100.0 deg is beyond ±90 deg"):
        rig.perturb(pitch=math.radians(100))
    with pytest.raises(RigError, match=r"pitch change of -95.0 deg"):
        rig.perturb(pitch=math.radians(-50)).perturb(pitch=math.radians(-45))
    rig.perturb(height=-1.0, pitch=math.radians(89))  # still above the ground, still looking ahead
