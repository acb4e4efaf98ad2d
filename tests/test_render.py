"""The ray-cast renderer: geometry with known answers, shadows, labels, visibility, backends."""

import math

import numpy as np
import pytest
import torch

from vrkit.data.bev import BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.geometry.transforms import OPENCV_TO_EGO, make_transform
from vrkit.render import Mesh, Renderer, Scene, SceneObject, Track, has_embree
from vrkit.render.usd import boxes_at
from vrkit.rig import CameraSpec, FThetaModel, PinholeModel, RigSpec


def _box_mesh(size, colour=(0.8, 0.1, 0.1)):
    L, W, H = size
    v = np.array([[x, y, z] for z in (0, H) for y in (-W / 2, W / 2) for x in (-L / 2, L / 2)], float)
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    return Mesh(v, f, colors=colour)


def _ground(half=200.0, colour=(0.3, 0.3, 0.3)):
    return Mesh([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], [[0, 1, 2], [0, 2, 3]], colors=colour)


def _pose(x, y, yaw=0.0):
    c, s = math.cos(yaw), math.sin(yaw)
    return make_transform(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([x, y, 0.0]))


def _rig(w=96, h=64, f=60.0, height=1.5):
    cam = CameraSpec("front", w, h, PinholeModel(f, f, (w - 1) / 2, (h - 1) / 2), make_transform(OPENCV_TO_EGO, np.array([0.0, 0.0, height])))
    return RigSpec("test", (cam,))


def test_box_projects_to_predicted_pixels_depth_and_bev_cells():
    size = (4.0, 2.0, 1.5)
    car = SceneObject("car", _box_mesh(size), Track.static(_pose(15.0, 2.0)), "car", "vehicle.car", 1)
    scene = Scene([SceneObject("ground", _ground(), semantic="road"), car])
    rig = _rig()
    out = Renderer(scene, shadows=False).render(rig)
    cam = rig.cameras[0]
    mask = out.instance[0] == 1
    rows, cols = np.nonzero(mask)
    # Predicted footprint in the image: project the box corners.
    boxes = Boxes3D.from_yaw([[15.0, 2.0, 0.75]], [size], [0.0], ["vehicle.car"])
    uv, depth, _ = cam.project_ego(boxes.corners()[0])
    u0, u1 = uv[:, 0].min().item(), uv[:, 0].max().item()
    v0, v1 = uv[:, 1].min().item(), uv[:, 1].max().item()
    # Pixel centres inside the projected hull: extremes within one pixel of the prediction.
    assert abs(cols.min() - u0) <= 1.0 and abs(cols.max() - u1) <= 1.0
    assert abs(rows.min() - v0) <= 1.0 and abs(rows.max() - min(v1, cam.height - 1)) <= 1.0
    # Depth along the optical axis on the rear face (x = 13) is 13 m everywhere on that face.
    face_pixel = cam.project_ego(torch.tensor([[13.0, 2.0, 0.75]], dtype=torch.float64))[0][0]
    r, c = int(round(face_pixel[1].item())), int(round(face_pixel[0].item()))
    assert out.depth[0, r, c] == pytest.approx(13.0, abs=1e-3)
    assert out.semantic[0, r, c] == scene.class_id("car")
    # Sky: depth 0, class 0.
    assert out.depth[0, 0, 0] == 0 and out.semantic[0, 0, 0] == 0 and out.instance[0, 0, 0] == 0
    # BEV: the scene's box covers exactly the cells whose centres lie in x 13..17, y 1..3.
    c3, s3, r3, cats, insts = boxes_at(scene, 0.0, np.eye(4))
    np.testing.assert_allclose(c3[0], [15.0, 2.0, 0.75])
    np.testing.assert_allclose(s3[0], size)
    grid = BEVGrid(x=(0.0, 30.0), y=(-10.0, 10.0), resolution=0.5)
    bev = grid.rasterize(Boxes3D(torch.tensor(c3), torch.tensor(s3), torch.tensor(r3), cats, torch.tensor(insts)))
    ii, jj = torch.nonzero(bev[0], as_tuple=True)
    assert (ii.min().item(), ii.max().item()) == (26, 33)  # x centres 13.25 .. 16.75
    assert (jj.min().item(), jj.max().item()) == (22, 25)  # y centres 1.25 .. 2.75
    assert bev.sum().item() == 8 * 4


def test_depth_is_along_the_optical_axis_for_a_wall():
    wall = Mesh([[10, -50, -5], [10, 50, -5], [10, 50, 20], [10, -50, 20]], [[0, 1, 2], [0, 2, 3]])
    out = Renderer(Scene([SceneObject("wall", wall, semantic="building")]), shadows=False).render(_rig())
    np.testing.assert_allclose(out.depth[0], 10.0, atol=1e-3)  # not the ray length: z in the camera


def test_ftheta_camera_sees_the_same_wall_and_blacks_out_past_its_fov():
    wall = Mesh([[10, -50, -50], [10, 50, -50], [10, 50, 50], [10, -50, 50]], [[0, 1, 2], [0, 2, 3]], colors=(0.5, 0.5, 0.5))
    w, h = 64, 64
    model = FThetaModel((w - 1) / 2, (h - 1) / 2, (0.0, math.radians(120) / w), math.radians(120))
    cam = CameraSpec("fisheye", w, h, model, make_transform(OPENCV_TO_EGO, np.array([0.0, 0.0, 1.5])))
    out = Renderer(Scene([SceneObject("wall", wall, semantic="building")]), shadows=False).render(RigSpec("f", (cam,)))
    fov = cam.fov_mask().numpy()
    assert out.depth[0][fov].min() == pytest.approx(10.0, abs=1e-3) and out.depth[0][fov].max() == pytest.approx(10.0, abs=1e-3)
    assert (~fov).any() and out.rgb[0][:, ~fov].max() == 0 and out.depth[0][~fov].max() == 0


def test_shadow_falls_where_the_sun_ray_is_blocked():
    sun = np.array([0.0, -0.6, 0.8])  # from the right (ego -y), 53 degrees up
    tower = SceneObject("tower", _box_mesh((2.0, 2.0, 6.0)), Track.static(_pose(12.0, 0.0)), "building")
    scene = Scene([SceneObject("ground", _ground(), semantic="road"), tower], sun=sun)
    cam = _rig().cameras[0]
    shadowed = torch.tensor([[12.0, 3.0, 0.0]], dtype=torch.float64)  # left of the tower: its shadow
    lit = torch.tensor([[12.0, -3.0, 0.0]], dtype=torch.float64)
    out = Renderer(scene).render(RigSpec("t", (cam,)))
    flat = Renderer(scene, shadows=False).render(RigSpec("t", (cam,)))

    def pixel(p):
        uv = cam.project_ego(p)[0][0]
        return int(round(uv[1].item())), int(round(uv[0].item()))

    (rs, cs), (rl, cl) = pixel(shadowed), pixel(lit)
    assert out.rgb[0, :, rs, cs].mean() < 0.7 * out.rgb[0, :, rl, cl].mean()
    np.testing.assert_allclose(flat.rgb[0, :, rs, cs], flat.rgb[0, :, rl, cl], atol=0.02)


def test_time_samples_move_objects_and_visibility_counts_occlusion():
    times = np.array([0.0, 1.0])
    mover = SceneObject("mover", _box_mesh((4.0, 2.0, 1.5)), Track(times, np.stack([_pose(10.0, 0.0), _pose(20.0, 0.0)])), "car", "vehicle.car", 2)
    wall = SceneObject("wall", _box_mesh((0.3, 1.5, 3.0), (0.6, 0.6, 0.6)), Track.static(_pose(7.0, -0.5)), "building")
    scene = Scene([SceneObject("ground", _ground(), semantic="road"), mover, wall])
    r = Renderer(scene, shadows=False)
    rig = _rig()
    # Halfway in time the mover is halfway: 15 m (its rear face at 13 m).
    mid = r.render(rig, 0.5)
    cam = rig.cameras[0]
    uv = cam.project_ego(torch.tensor([[13.0, 0.5, 0.75]], dtype=torch.float64))[0][0]
    rr, cc = int(round(uv[1].item())), int(round(uv[0].item()))
    assert mid.instance[0, rr, cc] == 2 and mid.depth[0, rr, cc] == pytest.approx(13.0, abs=1e-3)
    # Occluded by the wall at t = 0: visible fraction = visible pixels / pixels without the wall.
    occluded = r.render(rig, 0.0)
    alone = Renderer(Scene([SceneObject("ground", _ground(), semantic="road"), mover]), shadows=False).render(rig, 0.0)
    full = int((alone.instance == 2).sum())
    assert occluded.unoccluded_pixels[2] == full
    assert occluded.visible_pixels[2] == int((occluded.instance == 2).sum()) < full
    assert 0 < occluded.visibility(2) < 1


def test_static_labelled_object_visibility_from_its_own_bvh():
    car = SceneObject("car", _box_mesh((4.0, 2.0, 1.5)), Track.static(_pose(12.0, 0.0)), "car", "vehicle.car", 5)
    wall = SceneObject("wall", _box_mesh((0.3, 2.0, 3.0)), Track.static(_pose(8.0, 1.0)), "building")
    rig = _rig()
    out = Renderer(Scene([car, wall]), shadows=False).render(rig)
    alone = Renderer(Scene([car]), shadows=False).render(rig)
    expected = int((out.instance == 5).sum()) / int((alone.instance == 5).sum())
    assert out.visibility(5) == pytest.approx(expected, abs=0.05) and out.visibility(5) < 0.9
    assert out.visibility(99) == 0.0


def test_textures_are_sampled_at_the_hit_uv():
    tex = np.zeros((4, 4, 3), np.float32)
    tex[:, :2] = (1.0, 0.0, 0.0)  # left half red (u < 0.5), right half green
    tex[:, 2:] = (0.0, 1.0, 0.0)
    # A wall facing the camera; u runs along ego -y (to the right in the image).
    v = [[10, 5, -5], [10, -5, -5], [10, -5, 10], [10, 5, 10]]
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 1]], np.float32).reshape(2, 3, 2)
    wall = Mesh(v, [[0, 1, 2], [0, 2, 3]], colors=(1, 1, 1), uvs=uv, texture=0)
    out = Renderer(Scene([SceneObject("wall", wall)], textures=[tex]), shadows=False).render(_rig())
    row = out.rgb[0, :, 32]
    left, right = row[:, 30], row[:, 65]
    assert left[0] > 3 * left[1] and right[1] > 3 * right[0]


@pytest.mark.skipif(not has_embree(), reason="needs embreex")
def test_embree_and_numpy_backends_agree():
    car = SceneObject("car", _box_mesh((4.0, 2.0, 1.5)), Track(np.array([0.0, 1.0]), np.stack([_pose(9.0, 1.0, 0.3), _pose(12.0, 1.0, 0.3)])), "car", "vehicle.car", 1)
    scene = Scene([SceneObject("ground", _ground(50.0), semantic="road"), car])
    rig = _rig(32, 24, 20.0)
    a = Renderer(scene, backend="embree").render(rig, 0.5)
    b = Renderer(scene, backend="numpy").render(rig, 0.5)
    assert (a.instance == b.instance).mean() > 0.99 and (a.semantic == b.semantic).mean() > 0.99
    same = (a.instance == b.instance)
    np.testing.assert_allclose(a.depth[same], b.depth[same], atol=2e-3)
    np.testing.assert_allclose(a.rgb, b.rgb, atol=0.05)
