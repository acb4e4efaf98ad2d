"""Reading USD stages vrkit did not write: units, axes, labels, time, cameras, bad input."""

import math

import numpy as np
import pytest

from vrkit.errors import DataError
from vrkit.render.usd import camera_model, read_stage, semantic_label
from vrkit.render.usd_author import StageAuthor
from vrkit.rig import FThetaModel, PinholeModel, preset
from vrkit.testing import check_dataset_adapter
from vrkit_usd import USDSceneAdapter, stage_rig
from vrkit_usd.example import write_example_stage


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("VRKIT_CACHE", str(tmp_path / "cache"))


def test_conformance():
    check_dataset_adapter(USDSceneAdapter)


def test_centimetres_y_up_renders_like_metres_z_up(tmp_path):
    cam = preset("nuscenes_front").resized(80, 45).cameras[0]
    cm = USDSceneAdapter(path=write_example_stage(tmp_path / "cm.usda", units=0.01, up="Y", camera=cam), camera_width=80, lidar=False)
    m = USDSceneAdapter(path=write_example_stage(tmp_path / "m.usdc", units=1.0, up="Z", camera=cam), camera_width=80, lidar=False)
    np.testing.assert_allclose(cm.source_rig().cameras[0].sensor_to_ego, cam.sensor_to_ego, atol=1e-5)
    a, b = cm.frames("test")[1], m.frames("test")[1]
    assert float((a.images - b.images).abs().max()) <= 1 / 255 + 1e-6
    assert float((a.depth - b.depth).abs().max()) < 1e-3
    assert a.boxes.category == b.boxes.category == ("vehicle.car", "vehicle.truck")
    np.testing.assert_allclose(a.boxes.center.numpy(), b.boxes.center.numpy(), atol=1e-5)
    np.testing.assert_allclose(a.boxes.size.numpy(), [[4.5, 1.8, 1.25], [7.0, 2.4, 2.7]], atol=1e-5)
    assert float(a.boxes.yaw.abs().max()) < 1e-6  # height along z, heading along x


def test_both_semantic_label_forms_and_time_samples(tmp_path):
    path = write_example_stage(tmp_path / "s.usda")
    contents = read_stage(path)
    stage = contents.stage
    assert semantic_label(stage.GetPrimAtPath("/World/Parked")) == "car"  # legacy semantic:*:params:*
    assert semantic_label(stage.GetPrimAtPath("/World/Truck")) == "truck"  # SemanticsLabelsAPI
    assert semantic_label(stage.GetPrimAtPath("/World/Ego")) == ""
    data = USDSceneAdapter(path=path, camera_width=48, lidar=False)
    frames = data.frames("test")
    assert len(frames) == 3 and frames[1].neighbours == {-1: 0, 1: 2}
    # The ego drives at 5 m/s, the truck at 8 m/s, the parked car stays: seen from the ego, the
    # truck gains 0.3 m and the car falls back 0.5 m per 0.1 s frame.
    xs = np.array([f.boxes.center[:, 0].numpy() for f in frames])
    np.testing.assert_allclose(np.diff(xs, axis=0), [[-0.5, 0.3], [-0.5, 0.3]], atol=1e-6)
    np.testing.assert_allclose([f.ego_pose[0, 3] for f in frames], [0.0, 0.5, 1.0], atol=1e-9)


def test_camera_prims_pinhole_and_ftheta(tmp_path):
    from pxr import Sdf, UsdGeom

    a = StageAuthor(meters_per_unit=0.01, up_axis="Y")
    cam = UsdGeom.Camera.Define(a.stage, "/World/cam")
    cam.CreateFocalLengthAttr(18.0)
    cam.CreateHorizontalApertureAttr(20.955)
    cam.CreateVerticalApertureAttr(20.955 * 9 / 16)
    model, w, h = camera_model(cam.GetPrim(), 320)
    assert isinstance(model, PinholeModel) and (w, h) == (320, 180)
    assert 2 * math.degrees(math.atan(w / 2 / model.fx)) == pytest.approx(60.41, abs=0.01)
    assert (model.cx, model.cy) == pytest.approx((159.5, 89.5))
    fish = UsdGeom.Camera.Define(a.stage, "/World/fish").GetPrim()
    for name, value in {"fthetaWidth": 1920.0, "fthetaHeight": 1080.0, "fthetaCx": 960.0, "fthetaCy": 540.0, "fthetaPolyA": 0.0,
                        "fthetaPolyB": 0.0018, "fthetaPolyC": 1e-8, "fthetaPolyD": 0.0, "fthetaPolyE": 0.0, "fthetaMaxFov": 200.0}.items():
        fish.CreateAttribute(name, Sdf.ValueTypeNames.Float).Set(value)
    fish.CreateAttribute("cameraProjectionType", Sdf.ValueTypeNames.Token).Set("fisheyePolynomial")
    model, w, h = camera_model(fish, 480)
    assert isinstance(model, FThetaModel) and (w, h) == (480, 270)
    assert model.bw_poly[1] == pytest.approx(0.0018 * 4) and model.bw_poly[2] == pytest.approx(1e-8 * 16, rel=1e-5)
    assert model.cx == pytest.approx(239.5) and model.max_fov == pytest.approx(math.radians(200))


def test_authored_camera_round_trips(tmp_path):
    rig = preset("nuscenes_front").resized(96, 54)
    path = write_example_stage(tmp_path / "c.usda", camera=rig.cameras[0])
    read = stage_rig(read_stage(path), width=96)
    got, want = read.cameras[0], rig.cameras[0]
    assert (got.width, got.height) == (96, 54)
    np.testing.assert_allclose([got.model.fx, got.model.cx, got.model.cy], [want.model.fx, want.model.cx, want.model.cy], rtol=1e-5)
    np.testing.assert_allclose(got.sensor_to_ego, want.sensor_to_ego, atol=1e-5)


def test_polygons_display_colours_and_textures(tmp_path):
    import cv2

    img = np.zeros((8, 8, 3), np.uint8)
    img[:] = (0, 0, 255)  # BGR red
    cv2.imwrite(str(tmp_path / "red.png"), img)
    a = StageAuthor()
    a.xform("/World/ego")
    # A quad and a pentagon: 2 + 3 triangles, with uniform (per-polygon) display colours.
    a.mesh("/World/poly", [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [3, 0, 0], [4, 0, 0], [4.5, 1, 0], [3.5, 2, 0], [2.5, 1, 0]],
           [[0, 1, 2, 3], [4, 5, 6, 7, 8]], face_colors=[[1, 0, 0], [0, 0, 1]])
    a.mesh("/World/tex", [[0, 5, 0], [1, 5, 0], [1, 6, 0]], [[0, 1, 2]], color=(1, 1, 1), texture=str(tmp_path / "red.png"),
           uvs=[[0, 0], [1, 0], [1, 1]])
    scene = read_stage(a.stage).scene
    poly = next(o for o in scene.objects if o.name == "/World/poly")
    assert poly.mesh.num_faces == 5
    np.testing.assert_allclose(poly.mesh.colors[:2].reshape(-1, 3), [[1, 0, 0]] * 6)
    np.testing.assert_allclose(poly.mesh.colors[2:].reshape(-1, 3), [[0, 0, 1]] * 9)
    tex = next(o for o in scene.objects if o.name == "/World/tex")
    assert tex.mesh.texture == 0 and scene.textures[0][0, 0, 2] == 0 and scene.textures[0][0, 0, 0] == pytest.approx(1.0)


def test_bad_input_names_the_file_or_prim(tmp_path):
    with pytest.raises(DataError, match="nope.usda"):
        read_stage(tmp_path / "nope.usda")
    (tmp_path / "junk.usda").write_text("#usda 1.0\nthis is not usd {")
    with pytest.raises(DataError, match="junk.usda"):
        read_stage(tmp_path / "junk.usda")
    a = StageAuthor()
    a.xform("/World/ego")
    a.mesh("/World/bad", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 7]])
    with pytest.raises(DataError, match="/World/bad.*out of range"):
        read_stage(a.stage)
    b = StageAuthor()
    b.xform("/World/ego")
    b.mesh("/World/t", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], color=(1, 1, 1), texture=str(tmp_path / "missing.png"), uvs=[[0, 0], [1, 0], [0, 1]])
    with pytest.raises(DataError, match="missing.png"):
        read_stage(b.stage)
    c = StageAuthor()
    c.mesh("/World/m", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    with pytest.raises(DataError, match="no ego"):
        read_stage(c.stage)
    d = StageAuthor()
    d.xform("/World/ego")
    with pytest.raises(DataError, match="no meshes"):
        read_stage(d.stage)


def _car(a, path):
    a.mesh(path, [[-2, -1, 0], [2, -1, 0], [2, 1, 0], [-2, 1, 0], [-2, -1, 1.5], [2, -1, 1.5], [2, 1, 1.5], [-2, 1, 1.5]],
           [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]], color=(0.8, 0, 0))


def test_native_instances_and_point_instancers():
    from pxr import UsdGeom, Vt

    a = StageAuthor(frames=2)
    a.xform("/World/ego")
    a.mesh("/World/ground", [[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], [[0, 1, 2, 3]], color=(0.3, 0.3, 0.3))
    a.stage.CreateClassPrim("/Protos")
    a.xform("/Protos/Car")
    _car(a, "/Protos/Car/body")
    for k, x in enumerate([10.0, 20.0]):  # instanceable references to one prototype
        prim = a.xform(f"/World/Parked{k}", np.array([[1, 0, 0, x], [0, 1, 0, -8.0], [0, 0, 1, 0], [0, 0, 0, 1]]))
        prim.GetReferences().AddInternalReference("/Protos/Car")
        prim.SetInstanceable(True)
        a.label(f"/World/Parked{k}", "car", form="legacy")
    pi = UsdGeom.PointInstancer.Define(a.stage, "/World/Fleet")
    a.xform("/World/Fleet/Protos/Truck")
    a.label("/World/Fleet/Protos/Truck", "truck")
    _car(a, "/World/Fleet/Protos/Truck/body")
    pi.CreatePrototypesRel().SetTargets(["/World/Fleet/Protos/Truck"])
    pi.CreateProtoIndicesAttr([0, 0])
    pos = pi.CreatePositionsAttr()
    pos.Set(Vt.Vec3fArray([(10, 0, 0), (30, 5, 0)]), 0)
    pos.Set(Vt.Vec3fArray([(12, 0, 0), (30, 5, 0)]), 1)
    scene = read_stage(a.stage).scene
    from vrkit.render.usd import boxes_at

    centres, sizes, _, cats, _ = boxes_at(scene, 0.0, np.eye(4))
    # The class prim and the instancer's prototype are not drawn in place.
    assert cats == ("vehicle.car", "vehicle.car", "vehicle.truck", "vehicle.truck")
    np.testing.assert_allclose(centres[:, :2], [[10, -8], [20, -8], [10, 0], [30, 5]])
    np.testing.assert_allclose(sizes, [[4, 2, 1.5]] * 4)
    np.testing.assert_allclose(boxes_at(scene, 0.05, np.eye(4))[0][2, :2], [11, 0])  # time samples interpolate


def test_a_stage_without_labelled_objects_is_refused(tmp_path):
    a = StageAuthor()
    a.xform("/World/ego")
    a.mesh("/World/m", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    a.label("/World/m", "road")
    path = a.save(tmp_path / "unlabelled.usda")
    with pytest.raises(DataError, match=r"unlabelled.usda: no labelled objects .*\['road'\]"):
        USDSceneAdapter(path=path, rig="nuscenes_front").frames("test")


def test_unauthored_units_and_up_axis_fall_back_to_centimetres_and_y(tmp_path):
    cam = preset("nuscenes_front").resized(48, 27).cameras[0]
    path = write_example_stage(tmp_path / "cm.usda", units=0.01, up="Y", camera=cam)
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    stage.ClearMetadata("metersPerUnit")
    stage.ClearMetadata("upAxis")
    stage.GetRootLayer().Save()
    contents = read_stage(path)
    assert (contents.meters_per_unit, contents.up_axis) == (0.01, "Y")
    np.testing.assert_allclose(stage_rig(contents, 48).cameras[0].sensor_to_ego, cam.sensor_to_ego, atol=1e-5)


def test_geom_subsets_carry_their_own_materials():
    from pxr import Sdf, UsdGeom, UsdShade

    a = StageAuthor()
    a.xform("/World/ego")
    # Two quads in one mesh: the first bound (through a GeomSubset) to green, the rest to the mesh's red.
    a.mesh("/World/m", [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0], [3, 1, 0], [2, 1, 0]],
           [[0, 1, 2, 3], [4, 5, 6, 7]], color=(1, 0, 0))
    mesh = UsdGeom.Mesh(a.stage.GetPrimAtPath("/World/m"))
    subset = UsdGeom.Subset.CreateGeomSubset(mesh, "green", UsdGeom.Tokens.face, [0], UsdShade.Tokens.materialBind)
    UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(a._material((0.0, 1.0, 0.0), None))
    obj = next(o for o in read_stage(a.stage).scene.objects if o.name == "/World/m")
    colours = obj.mesh.colors[:, 0]
    centres = obj.mesh.vertices[obj.mesh.faces].mean(1)
    np.testing.assert_allclose(colours[centres[:, 0] < 1.5], [[0, 1, 0]] * 2)
    np.testing.assert_allclose(colours[centres[:, 0] > 1.5], [[1, 0, 0]] * 2)


@pytest.mark.parametrize("key, value, message", [
    ("upAxis", "X", "upAxis must be Y or Z (USD allows no other), got 'X'"),
    ("metersPerUnit", -1.0, "metersPerUnit must be a positive number, got -1.0"),
    ("metersPerUnit", 0.0, "metersPerUnit must be a positive number, got 0.0"),
    ("metersPerUnit", float("nan"), "metersPerUnit must be a positive number, got nan"),
])
def test_stage_units_and_axes_outside_the_standard_are_refused(tmp_path, key, value, message):
    from pxr import Usd

    path = write_example_stage(tmp_path / "s.usda", units=1.0, up="Z", camera=preset("nuscenes_front").resized(48, 27).cameras[0])
    stage = Usd.Stage.Open(str(path))
    stage.SetMetadata(key, value)
    stage.GetRootLayer().Save()
    with pytest.raises(DataError) as info:
        read_stage(path)
    assert str(info.value) == f"{path}: {message}"


def test_an_authored_focal_length_of_zero_is_refused_not_replaced():
    from pxr import UsdGeom

    a = StageAuthor(meters_per_unit=1.0, up_axis="Z")
    cam = UsdGeom.Camera.Define(a.stage, "/World/cam")
    cam.CreateFocalLengthAttr(0.0)
    with pytest.raises(DataError, match="focalLength and apertures must be positive, got 0.0"):
        camera_model(cam.GetPrim(), 320)
    cam.CreateFocalLengthAttr(18.0)
    cam.CreateHorizontalApertureAttr(0.0)
    with pytest.raises(DataError, match="got 18.0, 0.0"):
        camera_model(cam.GetPrim(), 320)


def _lens_camera(a, schema=None, **attrs):
    """A camera prim with an applied (unregistered) lens schema and ``omni:lensdistortion:*`` values."""
    from pxr import Gf, Sdf, UsdGeom

    prim = UsdGeom.Camera.Define(a.stage, "/World/Ego/cam").GetPrim()
    if schema:
        prim.AddAppliedSchema(schema)  # ApplyAPI refuses schemas usd-core does not know
    for name, value in attrs.items():
        kind = (Sdf.ValueTypeNames.Token if isinstance(value, str) else
                Sdf.ValueTypeNames.Float2 if isinstance(value, tuple) else Sdf.ValueTypeNames.Float)
        prim.CreateAttribute(f"omni:lensdistortion:{name.replace('__', ':')}", kind).Set(Gf.Vec2f(*value) if isinstance(value, tuple) else value)
    return prim


def test_ftheta_lens_distortion_schema_is_read_as_ftheta(tmp_path):
    a = StageAuthor()
    a.xform("/World/Ego")
    _car(a, "/World/car")
    prim = _lens_camera(a, "OmniLensDistortionFthetaAPI", model="ftheta", ftheta__nominalWidth=1920.0, ftheta__nominalHeight=1080.0,
                        ftheta__opticalCenter=(961.0, 541.0), ftheta__maxFov=200.0, ftheta__k0=0.0, ftheta__k1=0.0018,
                        ftheta__k2=1e-8, ftheta__k3=0.0, ftheta__k4=0.0)
    model, w, h = camera_model(prim, 480)
    assert isinstance(model, FThetaModel) and (w, h) == (480, 270)
    assert model.bw_poly[1] == pytest.approx(0.0018 * 4) and model.bw_poly[2] == pytest.approx(1e-8 * 16, rel=1e-5)
    # opticalCenter counts from the image corner, vrkit from the first pixel's centre.
    assert (model.cx, model.cy) == pytest.approx((961 / 4 - 0.5, 541 / 4 - 0.5))
    assert model.max_fov == pytest.approx(math.radians(200))
    # The stage's own rig gets the f-theta camera, not a pinhole.
    path = a.save(tmp_path / "fish.usda")
    assert isinstance(stage_rig(read_stage(path), 480).cameras[0].model, FThetaModel)
    # The schema alone: Omniverse renders its fallbacks (1936 x 1216, k1 = 0.00245, 200 degrees).
    b = StageAuthor()
    model, w, h = camera_model(_lens_camera(b, "OmniLensDistortionFthetaAPI"))
    assert isinstance(model, FThetaModel) and (w, h) == (1936, 1216) and model.bw_poly[1] == pytest.approx(0.00245)
    # The model token and the attributes without the schema say the same.
    c = StageAuthor()
    assert isinstance(camera_model(_lens_camera(c, None, model="ftheta", ftheta__k1=0.002), 64)[0], FThetaModel)


@pytest.mark.parametrize("schema, attrs, message", [
    ("OmniLensDistortionKannalaBrandtK3API", {"kannalaBrandtK3__k0": 0.1},
     "lens distortion schema OmniLensDistortionKannalaBrandtK3API is not supported; vrkit reads OmniLensDistortionFthetaAPI only"),
    ("OmniLensDistortionFthetaAPI", {"model": "opencvPinhole"},
     "lens distortion model 'opencvPinhole' (omni:lensdistortion:model) is not supported; "
     "vrkit reads OmniLensDistortionFthetaAPI (model 'ftheta') only"),
    (None, {"model": "lut"},
     "lens distortion model 'lut' (omni:lensdistortion:model) is not supported; vrkit reads OmniLensDistortionFthetaAPI (model 'ftheta') only"),
    (None, {"opencvFisheye__k1": 0.2},
     "lens distortion attributes omni:lensdistortion:opencvFisheye:* (model 'opencvFisheye') are not supported; "
     "vrkit reads OmniLensDistortionFthetaAPI (model 'ftheta') only"),
    ("OmniLensDistortionFthetaAPI", {"ftheta__k0": 0.01},
     "omni:lensdistortion:ftheta:k0 must be 0 (vrkit's f-theta model puts the optical axis through the optical centre), got 0.01"),
    ("OmniLensDistortionFthetaAPI", {"ftheta__nominalWidth": 0.0},
     "f-theta camera needs a positive omni:lensdistortion:ftheta:nominalWidth and nominalHeight, got 0 x 1216"),
])
def test_other_lens_distortions_are_refused_not_read_as_pinholes(tmp_path, schema, attrs, message):
    a = StageAuthor()
    a.xform("/World/Ego")
    _car(a, "/World/car")
    _lens_camera(a, schema, **attrs)
    path = a.save(tmp_path / "lens.usda")
    with pytest.raises(DataError) as info:
        stage_rig(read_stage(path))
    assert str(info.value) == f"{path}: /World/Ego/cam: {message}"


def test_a_lens_schema_and_an_older_projection_that_disagree_are_refused():
    from pxr import Sdf

    a = StageAuthor()
    prim = _lens_camera(a, "OmniLensDistortionFthetaAPI")
    prim.CreateAttribute("cameraProjectionType", Sdf.ValueTypeNames.Token).Set("fisheyeKannalaBrandtK3")
    with pytest.raises(DataError, match="^/World/Ego/cam: cameraProjectionType 'fisheyeKannalaBrandtK3' contradicts the "
                                        "OmniLensDistortionFthetaAPI lens; author one of them$"):
        camera_model(prim)


def test_several_class_labels_are_all_matched_and_vehicle_counts():
    from vrkit.render.usd import boxes_at, category_of, semantic_labels

    a = StageAuthor()
    a.xform("/World/ego")
    for k, (name, labels, form) in enumerate([("Truck", ["vehicle", "truck"], "labels"), ("Thing", ["vehicle"], "labels"),
                                              ("Bus", ["vehicle", "bus"], "legacy"), ("House", ["building"], "labels")]):
        a.xform(f"/World/{name}", np.array([[1, 0, 0, 10.0 * (k + 1)], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
        a.label(f"/World/{name}", labels, form=form)
        _car(a, f"/World/{name}/body")
    contents = read_stage(a.stage)
    assert semantic_labels(contents.stage.GetPrimAtPath("/World/Truck")) == ("vehicle", "truck")
    assert semantic_labels(contents.stage.GetPrimAtPath("/World/Bus")) == ("vehicle", "bus")  # two legacy instances
    assert category_of(["vehicle", "truck"]) == "vehicle.truck" and category_of("vehicle") == "vehicle.car"
    objects = {o.name: o for o in contents.scene.objects}
    got = {n: (objects[f"/World/{n}"].semantic, objects[f"/World/{n}"].category) for n in ("Truck", "Thing", "Bus", "House")}
    assert got == {"Truck": ("truck", "vehicle.truck"), "Thing": ("vehicle", "vehicle.car"), "Bus": ("bus", "vehicle.bus.rigid"),
                   "House": ("building", "")}
    centres, _, _, cats, _ = boxes_at(contents.scene, 0.0, np.eye(4))
    assert cats == ("vehicle.truck", "vehicle.car", "vehicle.bus.rigid")
    np.testing.assert_allclose(centres[:, 0], [10, 20, 30])


def test_rendered_usd_frame_json_names_its_semantic_classes(tmp_path):
    import json

    import cv2

    from vrkit.cli.main import main

    stage = write_example_stage(tmp_path / "street.usda", frames=1)
    out = tmp_path / "out"
    assert main(["render", str(stage), "--size", "48x27", "--no-lidar", "--out", str(out)]) == 0
    info = json.loads((out / "0000" / "frame.json").read_text())
    assert info["semantic_classes"] == ["road", "car", "truck"]  # id k is semantic_classes[k - 1]
    ids = cv2.imread(str(out / "0000" / "CAM_FRONT_semantic.png"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(ids)) <= {0, 1, 2, 3} and 1 in ids and 3 in ids  # the road and the truck ahead


_TF_TEXT = ("\n\tError in 'pxrInternal_v0_26_11__pxrReserved__::Sdf_TextFileFormatParser::_RaiseErrorPEGTL' at line 48 in file "
            "/opt/USD/pxr/usd/sdf/textParserHelpers.h : '/data/junk.usda:2:1: parse error matching "
            "pxrInternal_v0_26_11__pxrReserved___pegtl::internal::eof at 'this is not usd {' in </>\n'\n\tError in "
            "'pxrInternal_v0_26_11__pxrReserved__::UsdStage::Open' at line 1287 in file /opt/USD/pxr/usd/usd/stage.cpp : "
            "'Failed to open layer @/data/junk.usda@'")


def test_pxr_errors_are_shortened_to_their_messages(tmp_path):
    from vrkit.render.usd import _pxr_reason

    assert _pxr_reason(RuntimeError(_TF_TEXT), "/data/junk.usda") == (
        "line 2, column 1: parse error matching pegtl::internal::eof at 'this is not usd {' in </>")
    assert _pxr_reason(RuntimeError("x " * 300), "f.usda").endswith(" ...")
    # Real files, whatever the installed usd-core says about them: one line, the file first, no C++.
    (tmp_path / "junk.usda").write_text("#usda 1.0\nthis is not usd {")
    (tmp_path / "empty.usda").write_text("")
    (tmp_path / "cut.usdc").write_bytes(b"PXR-USDC\x00\x01")
    for name in ("junk.usda", "empty.usda", "cut.usdc"):
        with pytest.raises(DataError) as info:
            read_stage(tmp_path / name)
        text = str(info.value)
        assert text.startswith(f"{tmp_path / name}: cannot open USD stage: ") and "\n" not in text, text
        assert not any(s in text for s in ("Error in", ".cpp", "pxrInternal", "Failed to open layer")), text
