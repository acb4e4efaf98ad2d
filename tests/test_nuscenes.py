"""The nuScenes-format reader and exporter: round trip, tables, frame chains, bad input, the CLI."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from vrkit.data.boxes import Boxes3D
from vrkit.errors import ConfigError, DataError, UnsupportedRigError
from vrkit.geometry.transforms import make_transform, rotation_z
from vrkit.rig import RigSpec, preset
from vrkit.testing.boring import BoringDataset
from vrkit_nuscenes import NuScenesAdapter, bev_grid, bev_labels, export_nuscenes, load_tables, TABLE_NAMES
from vrkit_nuscenes.example import with_lidar

V = "v1.0-vrkit"
CATEGORIES = ("vehicle.car", "vehicle.emergency.police", "vehicle.bus.rigid", "human.pedestrian.adult")
VISIBILITY = (0.95, 0.9, 0.3, 0.5)


def _frames():
    """Two cameras, four boxes of mixed categories and visibilities, turned ego poses, lidar."""
    data = BoringDataset(num_frames=3, preset="nuscenes_6cam", cameras=2, width=64, height=36, cars=4)
    out = {}
    for split in data.splits():
        out[split] = []
        for k, f in enumerate(data.frames(split)):
            b = f.boxes
            boxes = Boxes3D(b.center, b.size, b.rotation, CATEGORIES, b.instance, torch.tensor(VISIBILITY, dtype=torch.float64))
            pose = make_transform(rotation_z(0.4 + 0.3 * k), np.array([310.0 + 2 * k, 1200.0 - k, 0.0]))
            out[split].append(with_lidar(f.replace(boxes=boxes, ego_pose=pose)))
    return out


@pytest.fixture(scope="module")
def source():
    return _frames()


@pytest.fixture(scope="module")
def exported(source, tmp_path_factory):
    return export_nuscenes(source, tmp_path_factory.mktemp("nusc") / "export", image_format="png")


@pytest.fixture
def copy(exported, tmp_path):
    """A private copy of the export a test may damage."""
    return shutil.copytree(exported, tmp_path / "copy")


def _adapter(root, **kw):
    return NuScenesAdapter(root, version=V, cameras=("CAM_FRONT_LEFT", "CAM_FRONT"), **kw)


def _edit(root, table, fn):
    path = root / V / f"{table}.json"
    rows = json.loads(path.read_text())
    fn(rows)
    path.write_text(json.dumps(rows))


# -- round trip ---------------------------------------------------------------------------------


def test_round_trip_calibration_boxes_and_bev(source, exported):
    data = _adapter(exported)
    assert data.splits() == ("train", "val")
    for split in data.splits():
        frames = data.frames(split)
        assert len(frames) == len(source[split])
        for k, (src, got) in enumerate(zip(source[split], frames)):
            assert got.rig.cameras == src.rig.cameras  # intrinsics and sensor_to_ego to 1e-12
            assert got.rig.name == src.rig.name
            np.testing.assert_allclose(got.ego_pose, src.ego_pose, atol=1e-12)
            assert got.boxes.category == src.boxes.category
            torch.testing.assert_close(got.boxes.center, src.boxes.center, atol=1e-9, rtol=0)
            torch.testing.assert_close(got.boxes.size, src.boxes.size, atol=1e-12, rtol=0)
            torch.testing.assert_close(got.boxes.rotation, src.boxes.rotation, atol=1e-9, rtol=0)
            # Visibility comes back as the middle of its nuScenes bin.
            assert got.boxes.visibility.tolist() == [0.9, 0.9, 0.2, 0.5]
            for definition in ("lss", "cvt"):
                grid = bev_grid(definition, x=(0.0, 32.0), y=(-16.0, 16.0), resolution=0.5)
                assert torch.equal(bev_labels(got.boxes, grid, definition), bev_labels(src.boxes, grid, definition))
            assert (got.images - src.images).abs().max() <= 0.5 / 255 + 1e-6  # PNG: only 8-bit rounding
            torch.testing.assert_close(got.lidar_points, src.lidar_points, atol=1e-5, rtol=0)
            assert got.timestamp == pytest.approx(0.5 * k)
            assert got.neighbours == {o: k + o for o in (-1, 1) if 0 <= k + o < len(frames)}


def test_instances_are_stable_across_frames(exported):
    frames = _adapter(exported).frames("train")
    ids = [f.boxes.instance.tolist() for f in frames]
    assert ids[0] == ids[1] == ids[2] and len(set(ids[0])) == 4


def test_bev_definitions_differ_as_documented(exported):
    boxes = _adapter(exported).frames("train")[0].boxes
    lss, cvt = bev_grid("lss"), bev_grid("cvt")
    keep = lambda grid, definition: [  # noqa: E731
        bool(bev_labels(boxes.select(torch.arange(4) == m), grid, definition).any()) for m in range(4)
    ]
    # car, police car, bus seen 20 %, pedestrian: LSS keeps every vehicle; CVT drops emergency and < 40 % visible.
    assert keep(lss, "lss") == [True, True, True, False]
    assert keep(cvt, "cvt") == [True, False, False, False]
    frame = _adapter(exported, bev="cvt").frames("train")[0]
    assert torch.equal(_adapter(exported, bev="cvt").bev_labels(frame), bev_labels(frame.boxes, cvt, "cvt"))
    assert _adapter(exported, bev="cvt").bev_labels(frame).shape == (1, 200, 200)
    with pytest.raises(ConfigError, match="unknown vehicle definition 'mine'"):
        _adapter(exported, bev="mine")


# -- what the export writes -----------------------------------------------------------------------


def test_export_tables_are_complete_and_consistent(exported):
    t = load_tables(exported / V)
    assert set(TABLE_NAMES) <= {p.stem for p in (exported / V).glob("*.json")}
    assert t.rows["map"] and (exported / t.rows["map"][0]["filename"]).is_file()
    assert {l["token"] for l in t.rows["log"]} == set(t.rows["map"][0]["log_tokens"])  # noqa: E741
    # Every foreign key resolves.
    links = {"sample": [("scene_token", "scene")], "sample_data": [("sample_token", "sample"), ("ego_pose_token", "ego_pose"), ("calibrated_sensor_token", "calibrated_sensor")],
             "sample_annotation": [("sample_token", "sample"), ("instance_token", "instance"), ("visibility_token", "visibility")],
             "instance": [("category_token", "category")], "calibrated_sensor": [("sensor_token", "sensor")], "scene": [("log_token", "log")]}
    for table, keys in links.items():
        for row in t.rows[table]:
            for key, target in keys:
                assert t.has(target, row[key]), (table, key, row[key])
    # prev/next links are mutual, timestamps are integer microseconds growing along them.
    for table in ("sample", "sample_data", "sample_annotation"):
        for row in t.rows[table]:
            if row["next"]:
                nxt = t.get(table, row["next"])
                assert nxt["prev"] == row["token"]
                if table != "sample_annotation":
                    assert isinstance(row["timestamp"], int) and nxt["timestamp"] - row["timestamp"] == 500_000
    # Lidar files exist for every frame (the frames had points), 4 x float32 x 5 per point.
    lidar = [sd for sd in t.rows["sample_data"] if "LIDAR_TOP" in sd["filename"]]
    assert len(lidar) == len(t.rows["sample"]) == 6
    assert all((exported / sd["filename"]).stat().st_size % 20 == 0 for sd in lidar)
    assert json.loads((exported / V / "splits.json").read_text()) == {"train": ["train-boring-train"], "val": ["val-boring-val"]}


def test_export_is_atomic_and_refuses_existing(source, exported, tmp_path):
    with pytest.raises(ConfigError, match="output folder exists"):
        export_nuscenes(source, exported)
    broken = {"train": [source["train"][0], "not a frame"]}
    with pytest.raises(AttributeError):
        export_nuscenes(broken, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []  # nothing half-written, no temporary folder left


def test_export_refuses_ftheta_cameras(tmp_path):
    frame = BoringDataset(num_frames=1).frames("train")[0]
    rig = preset("drivesim_ftheta_front").resized(64, 36)
    ftheta = frame.replace(rig=RigSpec("f", (rig.cameras[0].renamed("CAM_FRONT"),)), images=torch.zeros(1, 3, 36, 64))
    with pytest.raises(UnsupportedRigError, match="rectify"):
        export_nuscenes({"train": [ftheta]}, tmp_path / "out")


# -- frame chains ---------------------------------------------------------------------------------


def _lidar_ahead_export(tmp_path):
    """One frame, CAM_FRONT only, one lidar point 20 m straight ahead of the camera."""
    frame = BoringDataset(num_frames=1, width=64, height=32).frames("train")[0]
    cam = frame.rig.cameras[0]
    point = cam.position + np.array([20.0, 0.0, 0.0])
    frame = frame.replace(lidar_points=torch.tensor(np.array([point]), dtype=torch.float32), ego_pose=make_transform(rotation_z(0.5), np.array([5.0, 7.0, 0.0])))
    return export_nuscenes({"train": [frame]}, tmp_path / "ahead", image_format="png"), cam


def _move_camera_ego(root, metres):
    """Move the camera's ego pose ``metres`` forward (the lidar's stays), as a later camera timestamp would."""
    sds = json.loads((root / V / "sample_data.json").read_text())
    cam_pose_tokens = {sd["ego_pose_token"] for sd in sds if "CAM_FRONT" in sd["filename"]}

    def shift(rows):
        for r in rows:
            if r["token"] in cam_pose_tokens:
                yaw = 0.5  # the frame's ego yaw
                r["translation"][0] += metres * math.cos(yaw)
                r["translation"][1] += metres * math.sin(yaw)

    _edit(root, "ego_pose", shift)


def test_lidar_depth_follows_the_ego_pose_chain(tmp_path):
    root, cam = _lidar_ahead_export(tmp_path)
    row, col = round(cam.model.cy), round(cam.model.cx)
    depth = NuScenesAdapter(root, version=V).frames("train")[0].lidar_depth[0, 0]
    assert depth[row, col] == pytest.approx(20.0, abs=1e-4) and int((depth > 0).sum()) == 1
    _move_camera_ego(root, 1.0)  # the camera fired after the ego moved 1 m on: the point is 1 m closer
    for kw in ({}, {"motion_compensation": True}, {"ego_frame": "camera"}):
        depth = NuScenesAdapter(root, version=V, **kw).frames("train")[0].lidar_depth[0, 0]
        assert depth[row, col] == pytest.approx(19.0, abs=1e-4), kw


def test_ego_frame_and_motion_compensation(tmp_path):
    root, cam = _lidar_ahead_export(tmp_path)
    _move_camera_ego(root, 1.0)
    lidar = NuScenesAdapter(root, version=V).frames("train")[0]
    camera = NuScenesAdapter(root, version=V, ego_frame="camera").frames("train")[0]
    # Boxes in the camera's ego frame sit 1 m further back than in the lidar's.
    torch.testing.assert_close(camera.boxes.center[:, 0], lidar.boxes.center[:, 0] - 1.0)
    assert lidar.rig.cameras[0] == cam  # calibrated_sensor as is (LSS)
    data = NuScenesAdapter(root, version=V, motion_compensation=True)
    compensated = data.frames("train")[0].rig.cameras[0]
    np.testing.assert_allclose(compensated.position, cam.position + [1.0, 0.0, 0.0], atol=1e-9)  # CVT
    assert data.source_rig().cameras[0] == compensated


def test_camera_only_export_needs_camera_ego_frame(tmp_path):
    root = export_nuscenes({"train": BoringDataset(num_frames=2).frames("train")}, tmp_path / "cam")
    with pytest.raises(DataError, match="no LIDAR_TOP key frame.*ego_frame='camera'"):
        NuScenesAdapter(root, version=V).frames("train")
    frame = NuScenesAdapter(root, version=V, ego_frame="camera").frames("train")[1]
    assert frame.lidar_depth is None and len(frame.boxes) == 3


def test_resized_rig_and_foreign_rig(exported):
    data = _adapter(exported)
    small = data.source_rig().resized(32, 18)
    frame = data.frames("train", small)[0]
    assert frame.rig == small and frame.images.shape[-2:] == (18, 32) and frame.lidar_depth.shape[-2:] == (18, 32)
    with pytest.raises(UnsupportedRigError):
        data.frames("train", data.source_rig().perturb(pitch=0.1))
    resized = _adapter(exported, image_size=(32, 18))
    assert resized.source_rig() == small and resized.frames("val")[2].rig == small


def test_resize_then_crop_as_the_lss_loader(exported):
    """``crop`` keeps a window of the resized images; the principal point moves with it (LSS: 352x198 -> rows 48..176)."""
    full = _adapter(exported, image_size=(32, 18))
    cropped = _adapter(exported, image_size=(32, 18), crop=(2, 5, 24, 8))
    a, b = full.frames("train")[1], cropped.frames("train")[1]
    assert b.images.shape[-2:] == (8, 24) and b.lidar_depth.shape[-2:] == (8, 24)
    assert torch.equal(b.images, a.images[..., 5:13, 2:26])
    Ka, Kb = a.rig.intrinsics_tensor(torch.float64), b.rig.intrinsics_tensor(torch.float64)
    assert torch.allclose(Kb[:, 0, 2], Ka[:, 0, 2] - 2) and torch.allclose(Kb[:, 1, 2], Ka[:, 1, 2] - 5)
    assert torch.equal(Kb[:, :2, :2], Ka[:, :2, :2]) and b.rig == cropped.source_rig()
    assert torch.equal(b.lidar_depth, a.lidar_depth[..., 5:13, 2:26])
    with pytest.raises(ConfigError, match=r"crop: camera CAM_FRONT_LEFT: crop \[20, 5, 24, 8\].*does not fit in its 32x18 image"):
        _adapter(exported, image_size=(32, 18), crop=(20, 5, 24, 8)).source_rig()
    with pytest.raises(ConfigError, match=r"crop: expected crop \[left, top, width, height\]"):
        _adapter(exported, crop=(1, 2, 3))


def test_a_recipe_rig_can_be_resized_then_cropped():
    from vrkit.rig import load_rig

    rig = load_rig({"preset": "nuscenes_6cam", "resize": [352, 198], "crop": [0, 48, 352, 128]})
    ref = load_rig({"preset": "nuscenes_6cam", "resize": [352, 198]})
    cam, full = rig.cameras[0], ref.cameras[0]
    assert (cam.width, cam.height) == (352, 128)
    assert cam.intrinsics[1, 2] == pytest.approx(full.intrinsics[1, 2] - 48) and cam.intrinsics[0, 0] == full.intrinsics[0, 0]
    with pytest.raises(ConfigError, match=r"r.yaml: rigs.source.crop: camera CAM_FRONT"):
        load_rig({"preset": "nuscenes_front", "crop": [0, 0, 5000, 10]}, file="r.yaml", key="rigs.source")


# -- splits ---------------------------------------------------------------------------------------


def test_splits_option_and_fallback(copy):
    data = _adapter(copy, splits={"mine": ["val-boring-val"]})
    assert data.splits() == ("mine",) and len(data.frames("mine")) == 3
    with pytest.raises(DataError, match="split 'x' names scene 'nope'"):
        _adapter(copy, splits={"x": ["nope"]})
    (copy / V / "splits.json").unlink()
    assert _adapter(copy).splits() == ("all",) and len(_adapter(copy).frames("all")) == 6
    with pytest.raises(ConfigError, match="unknown split"):
        _adapter(copy).frames("train")


def test_a_splits_file_that_names_a_split_twice_is_refused(copy):
    # json.loads would keep the second "train" list and drop the first without a word.
    (copy / V / "splits.json").write_text('{"train": ["train-boring-train"], "val": ["val-boring-val"], "train": []}')
    with pytest.raises(ConfigError) as info:
        _adapter(copy)
    assert str(info.value) == f"{copy / V / 'splits.json'}: train: given twice in one JSON object; JSON would keep the last silently"
    (copy / V / "splits.json").write_text('{"train": ["train-boring-train"], "val": ["val-boring-val"]}')
    assert _adapter(copy).splits() == ("train", "val")


# -- bad input --------------------------------------------------------------------------------------


def test_unknown_camera_channel(exported):
    with pytest.raises(ConfigError, match=r"sensor\.json has no camera channel 'CAM_BACK'; camera channels: CAM_FRONT, CAM_FRONT_LEFT"):
        NuScenesAdapter(exported, version=V, cameras=("CAM_BACK",))
    with pytest.raises(ConfigError, match="no camera channel 'LIDAR_TOP'"):
        NuScenesAdapter(exported, version=V, cameras="LIDAR_TOP")


def test_a_missing_root_or_version_folder_names_the_option(copy, tmp_path):
    with pytest.raises(ConfigError) as info:
        NuScenesAdapter(tmp_path / "nowhere", version=V)
    assert info.value.key == "root" and str(info.value) == f"root: nuScenes data root not found: {tmp_path / 'nowhere'}"
    with pytest.raises(ConfigError) as info:
        NuScenesAdapter(copy)  # the default version, v1.0-mini, is not the one exported
    assert info.value.key == "version"
    assert str(info.value) == (f"version: {copy} has no version folder 'v1.0-mini' (the folder of the JSON tables); "
                               f"version folders there: {V}")


def test_missing_and_malformed_tables(copy):
    (copy / V / "instance.json").unlink()
    with pytest.raises(DataError, match=r"instance\.json: table missing"):
        _adapter(copy)
    (copy / V / "instance.json").write_text("[{")
    with pytest.raises(DataError, match=r"instance\.json: malformed JSON at line 1"):
        _adapter(copy)
    (copy / V / "instance.json").write_text('[{"token": "a"}]')
    with pytest.raises(DataError, match=r"instance\.json: row 0 \(token 'a'\): missing field\(s\) category_token"):
        _adapter(copy)


def test_dangling_token_names_table_and_token(copy):
    first = json.loads((copy / V / "sample_annotation.json").read_text())[0]
    _edit(copy, "sample_annotation", lambda rows: rows[0].update(instance_token="dead"))
    with pytest.raises(DataError, match=rf"instance\.json: no row with token 'dead' \(referred to by sample_annotation {first['token']}\)"):
        _adapter(copy).frames("train")


def test_filename_escaping_the_root_is_refused(copy):
    _edit(copy, "sample_data", lambda rows: rows[0].update(filename="../../etc/passwd"))
    with pytest.raises(DataError, match=r"filename '\.\./\.\./etc/passwd' escapes the data root"):
        _adapter(copy).frames("train")


def test_missing_image_fails_at_read_or_is_skipped(copy, capsys):
    sds = json.loads((copy / V / "sample_data.json").read_text())
    victim = next(sd for sd in sds if "CAM_FRONT__" in sd["filename"] and "val" in sd["filename"])
    (copy / victim["filename"]).unlink()
    frames = _adapter(copy).frames("val")
    with pytest.raises(DataError, match=rf"sample_data {victim['token']}: image file missing: .*{victim['filename']}"):
        [frames[k] for k in range(len(frames))]
    data = _adapter(copy, skip_bad_frames=True)
    assert len(data.frames("val")) == 2 and len(data.frames("train")) == 3
    assert "nuscenes: skipped 1 of 3 frame(s) of split 'val' with bad data" in capsys.readouterr().err
    assert [tok for tok, _ in data.skipped] == [victim["sample_token"]]


def test_bad_lidar_file(copy):
    sds = json.loads((copy / V / "sample_data.json").read_text())
    lidar = next(sd for sd in sds if "LIDAR_TOP" in sd["filename"] and "train" in sd["filename"])
    (copy / lidar["filename"]).write_bytes(b"\0" * 22)  # one point and a cut-off float: not read as one point
    with pytest.raises(DataError, match="holds 22 bytes, expected a multiple of 20"):
        _adapter(copy).frames("train")[0]
    assert _adapter(copy, lidar=False).frames("train")[0].lidar_points is None


def _damage(root, kind: str) -> tuple[str, str]:
    """Damage the middle val frame: ``(its sample token, the file the error must name)``."""
    token = _adapter(root).frames("val").tokens()[1]
    sds = [sd for sd in json.loads((root / V / "sample_data.json").read_text()) if sd["sample_token"] == token]
    camera = next(sd for sd in sds if "__CAM_FRONT__" in sd["filename"])
    lidar = next(sd for sd in sds if "__LIDAR_TOP__" in sd["filename"])
    if kind == "ego_pose":  # the reference (LIDAR_TOP) pose: a rotation that is not a unit quaternion
        _edit(root, "ego_pose", lambda rows: next(r for r in rows if r["token"] == lidar["ego_pose_token"]).update(rotation=[0.5, 0, 0, 0]))
        return token, str(root / V / "ego_pose.json")
    if kind == "nan_pose":
        _edit(root, "ego_pose", lambda rows: next(r for r in rows if r["token"] == camera["ego_pose_token"]).update(translation=[float("nan"), 0, 0]))
        return token, str(root / V / "ego_pose.json")
    if kind == "lidar":  # cut off mid-point
        path = root / lidar["filename"]
        path.write_bytes(path.read_bytes()[:-6])
        return token, lidar["filename"]
    assert kind == "image"
    import cv2

    cv2.imwrite(str(root / camera["filename"]), np.zeros((18, 32, 3), np.uint8))  # the table says 64x36
    return token, camera["filename"]


@pytest.mark.parametrize("kind", ["ego_pose", "nan_pose", "lidar", "image"])
def test_skip_bad_frames_skips_what_it_promises(copy, capsys, kind):
    token, file = _damage(copy, kind)
    # Without skip_bad_frames: reading the frame fails in one line naming the frame and the file.
    frames = _adapter(copy).frames("val")
    frames[0], frames[2]
    with pytest.raises(DataError) as err:
        frames[1]
    message = str(err.value)
    assert f"frame {token}" in message and file in message and "\n" not in message
    # With it: the frame is left out when the split is indexed, before any frame is read.
    data = _adapter(copy, skip_bad_frames=True)
    frames = data.frames("val")
    assert frames.tokens() == [t for t in _adapter(copy).frames("val").tokens() if t != token]
    assert [tok for tok, _ in data.skipped] == [token]
    line = capsys.readouterr().err
    assert f"nuscenes: skipped 1 of 3 frame(s) of split 'val' with bad data; first: frame {token}" in line and file in line
    assert all(frames[k].images.shape[-2:] == (36, 64) for k in range(len(frames)))
    assert len(data.frames("train")) == 3


def test_image_size_reads_png_and_jpeg_headers(tmp_path):
    import cv2

    from vrkit_nuscenes.reader import image_size

    pixels = np.zeros((37, 61, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), pixels)
    cv2.imwrite(str(tmp_path / "a.jpg"), pixels)
    cv2.imwrite(str(tmp_path / "p.jpg"), pixels, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert image_size(tmp_path / "a.png") == image_size(tmp_path / "a.jpg") == image_size(tmp_path / "p.jpg") == (61, 37)
    (tmp_path / "cut.jpg").write_bytes((tmp_path / "a.jpg").read_bytes()[:30])
    (tmp_path / "empty.png").write_bytes(b"")
    cv2.imwrite(str(tmp_path / "a.bmp"), pixels)
    assert image_size(tmp_path / "cut.jpg") is None and image_size(tmp_path / "empty.png") is None  # the caller decodes
    assert image_size(tmp_path / "a.bmp") is None


# -- the CLI --------------------------------------------------------------------------------------


def test_cli_export_then_read_back(tmp_path, capsys):
    from vrkit.cli.main import main

    out = tmp_path / "toy"
    args = ["export", "nuscenes:image_format=png", "toy:num_frames=2", "--split", "train", "--size", "64x32", "--out", str(out)]
    assert main(args) == 0
    assert "wrote 2 frame(s) of split(s) train from toy as nuscenes" in capsys.readouterr().out
    data = NuScenesAdapter(out, version=V, ego_frame="camera")
    assert data.splits() == ("train",) and data.source_rig().cameras[0].width == 64
    assert main(args) == 2
    assert "output folder exists" in capsys.readouterr().err
    assert main(["export", "nuscenes", "toy:num_frame=2", "--out", str(tmp_path / "x")]) == 2
    assert "did you mean 'num_frames'" in capsys.readouterr().err


def test_a_bad_frame_during_export_is_reported_on_its_own_line(copy, tmp_path, capsys):
    from vrkit.cli.main import main

    token, file = _damage(copy, "lidar")
    source = f"nuscenes:root={copy},version={V},cameras=[CAM_FRONT]"
    capsys.readouterr()
    assert main(["export", "nuscenes:image_format=png", source, "--split", "val", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "export nuscenes" in err  # the progress bar was drawn, then closed
    (line,) = [ln for ln in err.splitlines() if "error" in ln]
    assert line.startswith("vrkit: error: ") and f"frame {token}" in line and file in line
    assert err.endswith(line + "\n") and not (tmp_path / "x").exists()


def test_cli_frames_window(tmp_path):
    from vrkit.cli.main import main

    out = tmp_path / "one"
    assert main(["export", "nuscenes", "toy:num_frames=3", "--split", "val", "--frames", "1:2", "--size", "64x32", "--out", str(out)]) == 0
    assert len(NuScenesAdapter(out, version=V, ego_frame="camera").frames("val")) == 1
    assert main(["export", "nuscenes", "toy", "--frames", "a:b", "--out", str(tmp_path / "bad")]) == 2


def test_devkit_expectations_script(tmp_path):
    """The CI's devkit check compares against these; the script must keep working without the devkit."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("make_export", Path(__file__).parent / "devkit" / "make_export.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main([str(tmp_path / "e")]) == 0
    expected = json.loads((tmp_path / "e.expected.json").read_text())
    assert len(expected) == 12 and {v["channel"] for v in expected.values()} == {"CAM_FRONT", "CAM_FRONT_LEFT"}
    entry = next(iter(expected.values()))
    assert len(entry["boxes"]) == 4 and np.asarray(entry["boxes"][0]["corners"]).shape == (8, 3)


def test_plugin_spec_parsing():
    from vrkit.cli.export import parse_plugin_spec

    assert parse_plugin_spec("procedural:scenes={test: 1},frames_per_scene=4", "SOURCE") == (
        "procedural", {"scenes": {"test": 1}, "frames_per_scene": 4})
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        parse_plugin_spec("toy:8", "SOURCE")


# -- camera sweeps ----------------------------------------------------------------------------------


def test_sweeps_between_key_frames_interpolate_boxes(tmp_path):
    """Frame 1 of three turned into a camera sweep: its boxes come back interpolated from frames 0 and 2."""
    source = BoringDataset(num_frames=3).frames("train")  # cars and ego move linearly, so interpolation is exact
    root = export_nuscenes({"train": list(source)}, tmp_path / "sweeps", image_format="png")
    t = load_tables(root / V)
    s0, s1, s2 = t.rows["sample"]
    _edit(root, "sample", lambda rows: (rows.pop(1), rows[0].update(next=s2["token"]), rows[1].update(prev=s0["token"])))
    _edit(root, "scene", lambda rows: rows[0].update(nbr_samples=2))
    _edit(root, "sample_annotation", lambda rows: rows.__setitem__(slice(None), [r for r in rows if r["sample_token"] != s1["token"]]))
    _edit(root, "sample_data", lambda rows: [r.update(is_key_frame=False, sample_token=s2["token"]) for r in rows if r["sample_token"] == s1["token"]])

    assert len(NuScenesAdapter(root, version=V, ego_frame="camera").frames("train")) == 2
    with pytest.raises(ConfigError, match="sweeps=True needs ego_frame='camera'"):
        NuScenesAdapter(root, version=V, sweeps=True)
    frames = NuScenesAdapter(root, version=V, ego_frame="camera", sweeps=True).frames("train")
    assert len(frames) == 3 and frames.tokens()[0] == s0["token"] and frames.tokens()[2] == s2["token"]
    sweep = frames[1]
    assert sweep.neighbours == {-1: 0, 1: 2} and sweep.timestamp == pytest.approx(0.5)
    torch.testing.assert_close(sweep.boxes.center, source[1].boxes.center, atol=1e-9, rtol=0)
    torch.testing.assert_close(sweep.boxes.rotation, source[1].boxes.rotation, atol=1e-9, rtol=0)
    assert (sweep.images - source[1].images).abs().max() <= 0.5 / 255 + 1e-6


def test_slerp_known_answer():
    from vrkit_nuscenes.reader import _slerp

    np.testing.assert_allclose(_slerp(rotation_z(0.2), rotation_z(0.6), 0.25), rotation_z(0.3), atol=1e-12)
    np.testing.assert_allclose(_slerp(rotation_z(3.0), rotation_z(-3.0), 0.5), rotation_z(math.pi), atol=1e-12)  # the short way round


def test_splits_do_not_depend_on_what_happens_to_be_importable(copy, monkeypatch):
    import sys
    import types

    (copy / V / "splits.json").unlink()
    without = _adapter(copy).splits()
    # a devkit that would name other splits changes nothing unless asked for
    fake = types.ModuleType("nuscenes.utils.splits")
    fake.create_splits_scenes = lambda verbose=False: {"train": ["train-boring-train"], "val": ["val-boring-val"]}
    monkeypatch.setitem(sys.modules, "nuscenes", types.ModuleType("nuscenes"))
    monkeypatch.setitem(sys.modules, "nuscenes.utils", types.ModuleType("nuscenes.utils"))
    monkeypatch.setitem(sys.modules, "nuscenes.utils.splits", fake)
    assert _adapter(copy).splits() == without == ("all",)
    with pytest.raises(ConfigError, match="splits: 'official' reads nuscenes-devkit's scene lists"):
        _adapter(copy, splits="official")  # this copy's version has no official lists
