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


# -- a reference render from the renderer before its performance work ---------------------------
# Made with the code of commit defc22b on the scene below (Embree backend), as npz, zlib and
# base64: RGB in 8 bits, depth float32, semantics, instances and both visibility counts.
_REFERENCE = (
    "UEsDBC0AAAAIAAAAIQCDi/dG//////////8HABQAcmdiLm5weQEAEAAAFwAAAAAAAJIJAAAAAAAAlZjbU5NJGsZ7b7cK2D+BO3erKN1xvdryyirwsMMM"
    "N3sxOyORAEISciAHDhOBAOF8SAKImkAE+QA5acADKrO6B0Z3rLFquNXaEWec/eQ/EMbgPm93f4eQuDX7YLrfft/f14HK2/C0o5/8ubTss1+xBhY8VFXt"
    "q/Qe+mPhoQuBjw4VFR467/b6vRUui9tbVU35koo6XzXyvtoKTzXWvz1aVPiHosKjx4oKj/3+d0WFLYX/t37d29PT3dUVDnd2dnZ0dLSbhCWS4XBXV3dP"
    "T29/f18fsd2c5jwXxSC6ienr6+8fGhwcGOBwb6XD+3m3rh4AvRwZGBgcHIpGIsPDQ5yusHm+6NPVTwARQ8PDkUh0dGQkFotGCbfUuL8YokeoOER1AqLR"
    "WGxkZHR8/OLFsbGxUfD+audZeoQrFoulRlAfRfHixfHxePzKlcuXL1+6NG7xVjrOlufnh/LyMOSXl6cs+eOXLqF45Uo8nkxOTk5OTEwkEhZPha08lJ8H"
    "Li9PcokESgCSyZmZa9euTU9PT01ZnK4aCyDJ5ZenyvOnplACMDNzHZqfn5+bm7M4HNXEtXEuj3NIo0jMTegGtLJisdkqz5m4ELiVFaoRc/9+ELoHWWpq"
    "KnQOA3GUv8/1/DlxzyFLVXV1ESnvyJEjbZubrpTL9VzXz3PEzb2be/fOarVyzgnupOBOOU85UZv7eW52lrh0enY2fe7cOc5RnBYcz/OXkiZuf39fURS7"
    "nXMUYk2cXYSKklYU4vgSiRMnbJAilikxKZLl+8nSvh4oIrBpCc7ZTJUckY1HtbW1WkYUc8ZKdlIu9rMX+xkV5T1JX+lVPfFeamYmg9d/Yq6ZmfcGJ6Vn"
    "FGVpcXFhYUE0F3WXSfOipVBeXFxaXl5eAksw0YIXLUcEkMUlgqjzVji85Dn/uVM8wMucIGSFujCVEo2Khbf2rGuZP7IstMIJatNUam1tbXV1NUW4327x"
    "3DDpJgdSKAO6c/v27Vu3biFac9ZV1PNHRHE1RfU1FIHcWV9fv3v37h0I563SZ6GjC4UKLJaUpYDyKAN68OABtT+dD5en2h/SuHzOyeMB6K/QV9DGhsXt"
    "rwkYXD5xGxtUI+bv0N9IjyyegK3xAPeIl4h5/Pjx10LgHE0mLgROlgA9e+aAvoUs9Q3O5gPct1zPoK0t4rYgi7fxQikpv6ysLPT1pj/lD2zpepskbvLt"
    "5Nu3GucCd0pwp12nXagl3yYnJojb3Z2Y2PU1tXBuN5HY3RUcz/NXYldwKCbsdo0DmCDOLkIMiQRxiPagxIkTdpzfOIRVSmQTkiVuT5b29CAuApuWiMeB"
    "2UyVHJGNR3gjLSOKOeN4dlIu9rIXe3sf5oxqViLX2shmP2fO/PDqF+kHoV+AGMLf8NoPAj9COtfhyHpYY0yCI3B9EHj9+rWJ85qfS5khQ5UwGAFrQUG4"
    "oIAGqzVl/Y1R/YmLczAmTeFs7qcDsoYvdAYNroA4o/ofXdauls7WA5xRVXVZu1s7201cGJxR3dkpKS4u2dnZeWPtDcEFZXJvdjQ9eUIcDvxja197Uy+p"
    "AC4n/Omnx1LHjlH+CZc6RtyoOqqq/R3NnPOC+5PgPvZ97ENtTB2LxYhT1VhMHegMco5iVXA8z19RtaSEOBUeyOUSHEKsiXOJEEM0ShzsFf1QkeJiFxSJ"
    "8GVKTFHORiIlkCpLqh5ERODUEpxzmio5IiePnE6nlhHFnHEkOykXavZC+3CGhfRVBgk2s67h+lrAwwfTuTIRBvl99W5nncNWW1NzvlrqfE1Nrc1R53TX"
    "+/xMqLkx4Kv3EIlfkrVSNpudKE+9L9DYzLGWYHNTg9/n9bhdLmddnYOrrs7pcrk9Xp+/oak52EJcqJWTAaD19R6Pm8vjqa8HFOBUawhYd7gj1NZyAWhj"
    "A2C/3wdhCjQ0NAK60NIW6gh3M9bf2x3uBNoKNvhlM9TUROOXQTCtgDrD3b39jA0PDuAi0AW2vT0Uamtr5WprC4Xwe6Qz3FXp7RsYHGZsNBaNDA0O9OMi"
    "IG4NQnQTwDWgf6DREYnGSlj8yqXxi2OjIzDs/ELA7T03+PjYYN9HRqsqqPOmp64mJycS5N7h3cntCyGEZ4djT7hdxMHczMOkKpovhzEnTWs+XJmtsxMH"
    "C6EbjtUDEnaj9jxxz1/8TwVfvKiqPBo8fPgdPK/QrJI+fjzNvW2aD2llNg3HXAFXffiwkoax404YX8ePk88jq0cTGUQ4YRtZakUQlOX/JKP7wiCli4oU"
    "hUlM7ioNsxxhcuUmjBmMyU2ShRQ+ku+xv88Yn6hsYvRgBjTfCBx5U8OSmjmZoO8ADfheT5ldrGlXvBjnZCrD7GrfrJj4AXmfoQxOzvLAafUM86yFBsbQ"
    "V+gq9BTdH3GBpOsi7ovoLXRWYmJSYuhAasDLHOW3zTHegLgyov0mklenODZzbXqKWpWjaFahyxzCZsmp6WszxM0pRFJXExuniymNdLWcxF6glDlgC9fn"
    "Z4kEepVfSqWSyauAiJqdv77A2PLSgt75etuL+yd1/ewcqKVlxm7eWFleWgSL28IscCmEdGO4vlD/l+WVGzcZW1uFZQfLrw0L4togrwJk9Fdqqm6mVk+y"
    "dTpIOEXC4mfae/LvsPPuk9BXGzDk9+6Re79DR88Qt+zr6/e8Z4n7B9nsR48ePpS+nFtzGSD18OEjbyVxT58+/Qb6F/QkS5T9xltDnLTH331Aju+2fPbP"
    "tsrKduF5heBWg0HhbXf5QCOccKCttLSsTCzJ2eIrGCSfRzaOJjK7cML2T4RVTvAK1aSx5QZQukAHpUtLEwkW39P30C2wNsLkyk0YM5gMl7knXbQMGNPL"
    "JsaA5RPYTxjRuCGDM+UYvbGWyrLNmtEljOnvmNNDi4kfkL0MZXBylgdOq2eYZy00MPby5ffQv3OI8i9f6pgAs8jvBSbB7e1tndRofUEVAMS92pakgZog"
    "orZfEQZt6+gB8QIRjElzvy2VQUgIDp444x6wnSGRa28ngDGTwc95U+jqAHCGvTYZ9x9zuvuOwJnTp8/odlzXQUPf2nka0o30QXuu2/AOzr0xS82QTIY5"
    "h9vyptA/c2izeHOzOzyx39enjmiPw/2WFAtvq/KBMsWq2uOn/37ktpdXI2qkpJgcJhk+msggFsMtC6sc4YkI1aSx5cZQOs1iSvf2RqJMYoKTpDbC5MpN"
    "GNMYky3l4bDwkXwPVWVMs6nDJsaAaSAWHLlYw5KaOT0VwX5M1VNmF2vaFS/GOZnK6aHFxA9I5qeVwclZHjitftBkazMx/wVQSwMELQAAAAgAAAAhABzS"
    "gJb//////////wkAFABkZXB0aC5ucHkBABAAgB4AAAAAAADeBwAAAAAAAO1XC1BU5xnd9Y2AGgmlMYluhYgUFCLYB3H3++4yEZmMPFQ0GKn1AYkhQiui"
    "jSbGBCOLFllkqkIVQWmcKh3AR6wvfGXs2CAIqZKOdAxN1GoEsaOAkmR7z/Xe8HtZjGZMSGf8Zs7c7/8e55z59+7Mbm5k7MToOKNhkWGp79yE1DkLfENN"
    "vuMSQ3wDTL6JKQsWLpiVPDNlwdwE1MfPei01Qa6nvjLrNwnyeeSYANOYkABTSJBfgOlN07eJ/oZH8b2FwxElGQ3RkkFG/MIYqbv96EPz9kP1Z/g/8jfj"
    "W/hzOBz8HZhSo1nC+6e9g3fur/lrOBzX5HqzAuRirwMGoffw/eHejHfdX4cXo+DDKHjW++uYe7hxR+vu90+8M82P6Fd/l0bZX4fvhx3NnfwZdB5Ef5p3"
    "/f0ZvqP7M6r+vpLfPzx/JfvT6/dQIdbuvkODcN8PFg7HXjYY/sqpVfv4YsEJduZPe/eMqj/xznrofOo/a/H+HsTfhrw8a54Mvb88tQ7ky9D7+32YmzSs"
    "zF0a5TNQur55kPRn78GK9jul6dJzgenS56XvKP5cv4yVTjSGStV1P1X8tUwKkHp5jJLyBX4NG1StfOF8qrJSAuANHheq/lCrlPGhikplpuPzhT+T4G+7"
    "7A9z8Bcq+7sq+8PZTeevVfbXW/Yn8mpalYKm5mvNsTQF8Cb6Q80uI1uA+P1wdn8alwjNX5Xu/jROuzqXLTyzhf3WVYEK9J8vam0CbgnAWfMXIPtrVu9P"
    "P9MqPOHPqN4f/Incei2tBmTY+kk2GfAGaPeHutYDMtWnvpYp9JzlmcI87s+mq+l1RA083ZPOMyD6uyD7G6DW3dSnmIs1DQN00Ped7boJu+5OcqDG9RCf"
    "lqH5S5P9Vas17QnUCM8aoS6iWrdzWrdfo+MSNaqd8OLcv27r13DpInd10hPP99p1Nu+ict7Pbo7dztky7DK0XKzpoa/ndDHnrHcvTlFbrDW++DZfVSHm"
    "4rlJzRuFmpY36c6NXezpZ5q+QVPLNw94lQsFbFZRpJ63CGdttkhFgbAj7oq1AmG+UMe1ReATd0UvMbtjOUpApIpo9an1o1VECeeo+4R+TzvH6LQidXvo"
    "P+jviEfxKB7FoxDjyS9W8AV3M3e3j67i9rVsHh86ibvbx72i7eZsNhpMvG4+8a+5ytLdfvTx/twUXlnnw3mZL7Fr8VTqbj/6WFK4mNvqA3iKTzI3j7X/"
    "4PyN3r+U084FcfLLi9m2dksnf6YNo/ijx2/xKzOfl04npksNJwulTb4HpNlHa6X9py5J45bclrIW9bYO3+pm9Ts92Lq134+tttinrC4Vw6x7wodbN7V4"
    "W18+5aMAOWroYQaz2MEuOMAFzpjqWIYGtDR/De7v0Vtplzq9f6aYiZRydhiP3bic/eJK+GbRRzzykxbeNdZVShj/hLT3yDNSWEWQlDQlVP6fc0T+L3qY"
    "d06MkhacmywtommS/1tx0jMF0xUgRw09zBxbEyEZ/mBVdsEBLnBOqJusaEBL+3wLJmeQ1+ptnfztmL7X8mRtGR3w92DD9XAeMWUx77hi59RrW/noZ7u5"
    "6NpxHhJYw16H6uXv2REFVT1beNXydk5b52CPEUaptfYOkKOGHmbMXtc4sPSisgsOcIFT/h+taEALmmfi+/DsoUto2Revd/IXv7Pd7GmdQVv+foxuJ/Tl"
    "pel+/N8hE7j49Tl86fxS/uCojQ9PWMtl6/PZXFHEU05u4+XHS3jsnjK+UbyLbev3cH/7+wqQo4YeZjCLHeyCA1zghD9oQAua0K6/OJ1Ch143O3tH/ea7"
    "0O8mZdAMr+MUva+NIhMfZ8+Lfuwz0Mxj3CK5xRDP5PoqN4SlcdzhZfxseDr7z1zJJ0psXBm8istb7gA5auhhBrPYwS44wAVOcEMDWtCENjx09R3qU5xv"
    "ybn8HIWszqZRvQ7SjvpPaWBFT47Y6MEXS34iv7ujmT7+BZ8yWXlfWwT3So7m86tj+fr0OM5qeIn/4R2vADlq6GEGs9jBLjjABU5wQwNa0IQ2PHTlb+Gs"
    "y+a4j9ss756IoX7e2eSYXU7HvqymXMvn5LnTyCkxbuyf68nzMp9m7zAfzqj049jA0fxY6rNs3hTMyeUhCpCjhh5mMIsd7IIDXOAENzSgBU1ow0NX/hDz"
    "Eu2W3L940MHnp1HTJ5n0wb+L6WdXD9LBsbU0r+kzmm++SaVFRl6R1ZdHzHfjqIhBvH+kB08d5MnTev5IAXLU0MMMZrGDXXCAC5zghga0oAnte3lD3NhT"
    "Z/Z6ocLy3oinqKJ8EnmUvk3rp6ynZW9up6djD5DNcZJ25J8lH2qg3sYrFNHcTC880UKD371F6b9sV4AcNfQwg1nsYBcc4AInuKEBLWhC+5v8IYqTwizl"
    "R2osJVeGULUtnP4TlEJvDM+k0NUbKOPGnyh5STl9FXyAbgcfp6mZJ+mPVEWhM2uopLFWAXLU0MMMZrGDXXCAC5zghga0oHk/3hBZn54Zl7MuydLSWmvZ"
    "3j6Yhpz9OY2Z9yLV90ijf11fScWFObR/az61u22h/CvbKDe8hBr8S+nQxjIFyFFDDzOYxQ52wQEucIIbGtCC5v36QwRcTje37vytZY7L3yy7gvtQ0Bkf"
    "urCbKP2xaXRuaBK91vcN+mfLCrIvWkUpWWvIPyyHPty4VgFy1NDDDGaxg11wgAuc4IYGtLry8T9QSwMELQAAAAgAAAAhAA/zk6D//////////wwAFABz"
    "ZW1hbnRpYy5ucHkBABAAAAgAAAAAAADVAAAAAAAAAJvsF+obEMnIUMZQrZ6SWpxcpG6loF6Taaiuo6Cell9UUpSYF59flJIKEndLzClOBYoXZyQWpAL5"
    "GkY6CkYmOgomBpo6CrUK5AAuBtoBJiAYDOqYcStDAczYjR+s6liBgLA6RkaQOkYgAEmxgAATFDOzsDAiAZg6Rpg6RigmqA4E8KiDyMIl8alDAcyoXJzq"
    "0ACRyoYJwJ62RzAgroyAqiNGLSRTDZQ6AtHPCsqGSJkLAtjYKFDHiK4Kh70ghcD0R1ApGDAMmDqiFDKQoI4IhdAYJEYZAFBLAwQtAAAACAAAACEA537g"
    "uf//////////DAAUAGluc3RhbmNlLm5weQEAEAAACAAAAAAAAI0AAAAAAAAAm+wX6hsQychQxlCtnpJanFykbqWgXpNpqK6joJ6WX1RSlJgXn1+UkgoS"
    "d0vMKU4FihdnJBakAvkaRjoKRiY6CiYGmjoKtQrkAC6GUTBEAQsQkKqOEQQYmJiYGJiZmYGYOupAgFh1QJV41BHrDwLqiFE2CkbB0AfgpM7ICMyo1FOH"
    "yKoEzSPswFGAHwAAUEsDBC0AAAAIAAAAIQC+NzqX//////////8LABQAdmlzaWJsZS5ucHkBABAAwAAAAAAAAABcAAAAAAAAAJvsF+obEMnIUMZQrZ6S"
    "WpxcpG6loG6TaaGuo6Cell9UUpSYF59flJIKEndLzClOBYoXZyQWpAL5GiY6CkaaOgq1CmQDLkYGCJCF0kxQmgtKM0NpISjNAqWVoTQAUEsDBC0AAAAI"
    "AAAAIQDhqTz+//////////8OABQAdW5vY2NsdWRlZC5ucHkBABAAwAAAAAAAAABcAAAAAAAAAJvsF+obEMnIUMZQrZ6SWpxcpG6loG6TaaGuo6Cell9U"
    "UpSYF59flJIKEndLzClOBYoXZyQWpAL5GiY6CkaaOgq1CmQDLkYGCJCF0kxQmgtKM0NpMSjNAqWVoTQAUEsBAi0DLQAAAAgAAAAhAIOL90aSCQAAABcA"
    "AAcAAAAAAAAAAAAAAIABAAAAAHJnYi5ucHlQSwECLQMtAAAACAAAACEAHNKAlt4HAACAHgAACQAAAAAAAAAAAAAAgAHLCQAAZGVwdGgubnB5UEsBAi0D"
    "LQAAAAgAAAAhAA/zk6DVAAAAAAgAAAwAAAAAAAAAAAAAAIAB5BEAAHNlbWFudGljLm5weVBLAQItAy0AAAAIAAAAIQDnfuC5jQAAAAAIAAAMAAAAAAAA"
    "AAAAAACAAfcSAABpbnN0YW5jZS5ucHlQSwECLQMtAAAACAAAACEAvjc6l1wAAADAAAAACwAAAAAAAAAAAAAAgAHCEwAAdmlzaWJsZS5ucHlQSwECLQMt"
    "AAAACAAAACEA4ak8/lwAAADAAAAADgAAAAAAAAAAAAAAgAFbFAAAdW5vY2NsdWRlZC5ucHlQSwUGAAAAAAYABgBVAQAA9xQAAAAA"
)


def _reference_scene():
    """Every shading path: textures (mip levels), per-corner colours, shadows from static and
    moving objects, static and moving labelled objects (two sharing a mesh), a fisheye."""
    checker = np.kron((np.indices((8, 8)).sum(0) % 2)[..., None] * 0.5 + 0.3, np.ones((4, 4, 1))) * np.array([1.0, 0.9, 0.8])
    h = 200.0
    ground = Mesh([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], [[0, 1, 2], [0, 2, 3]], colors=(0.6, 0.6, 0.6),
                  uvs=np.array([[[0, 0], [40, 0], [40, 40]], [[0, 0], [40, 40], [0, 40]]], np.float32), texture=0)
    facade = Mesh([[30, 12, 0], [30, -12, 0], [30, -12, 9], [30, 12, 9]], [[0, 1, 2], [0, 2, 3]], colors=(0.9, 0.8, 0.7),
                  uvs=np.array([[[0, 0], [3, 0], [3, 1]], [[0, 0], [3, 1], [0, 1]]], np.float32), texture=1)
    tower = _box_mesh((2.0, 2.0, 7.0))
    tower.colors = np.random.default_rng(0).uniform(0.2, 0.9, (tower.num_faces, 3, 3)).astype(np.float32)
    car = _box_mesh((4.2, 1.8, 1.5), (0.1, 0.3, 0.8))
    ped = _box_mesh((0.5, 0.5, 1.8), (0.9, 0.6, 0.2))
    times = np.array([0.0, 1.0])
    objects = [
        SceneObject("ground", ground, semantic="road"),
        SceneObject("facade", facade, semantic="building"),
        SceneObject("tower", tower, Track.static(_pose(14.0, 4.0)), "building"),
        SceneObject("pole", _box_mesh((0.2, 0.2, 4.0), (0.5, 0.5, 0.5)), Track.static(_pose(8.0, -2.6)), "pole"),
        SceneObject("parked", _box_mesh((4.5, 1.9, 1.6), (0.7, 0.7, 0.1)), Track.static(_pose(13.0, -3.5, 0.1)), "car", "vehicle.car", 3),
        SceneObject("car1", car, Track(times, np.stack([_pose(9.0, 1.5, 0.2), _pose(13.0, 2.0, 0.3)])), "car", "vehicle.car", 1),
        SceneObject("car2", car, Track(times, np.stack([_pose(20.0, -1.0, 3.0), _pose(17.0, -1.2, 3.1)])), "car", "vehicle.car", 2),
        SceneObject("ped", ped, Track(times, np.stack([_pose(6.0, 3.0), _pose(6.0, 5.0)])), "person", "human.pedestrian", 4),
        SceneObject("cart", _box_mesh((1.0, 1.0, 1.0), (0.2, 0.8, 0.2)), Track(times, np.stack([_pose(-3.0, 6.0), _pose(-3.0, 8.0)])), "cart"),
    ]
    stripes = np.zeros((16, 16, 3))
    stripes[:, ::4] = 1.0
    return Scene(objects, textures=[checker, stripes])


def _reference_rig():
    front = CameraSpec("front", 40, 24, PinholeModel(24.0, 24.0, 19.5, 11.5), make_transform(OPENCV_TO_EGO, np.array([0.0, 0.0, 1.6])))
    yaw = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # looking left (ego +y)
    fisheye = CameraSpec("left", 40, 24, FThetaModel(19.5, 11.5, (0.0, math.radians(100) / 20), math.radians(200)),
                         make_transform(yaw @ OPENCV_TO_EGO, np.array([0.5, 0.5, 1.8])))
    return RigSpec("reference", (front, fisheye))


def _quantised(out):
    return {
        "rgb": np.clip(np.rint(out.rgb * 255), 0, 255).astype(np.uint8),
        "depth": out.depth.astype(np.float32),
        "semantic": out.semantic.astype(np.int8),
        "instance": out.instance.astype(np.int8),
        "visible": np.array(sorted(out.visible_pixels.items()), dtype=np.int64).reshape(-1, 2),
        "unoccluded": np.array(sorted(out.unoccluded_pixels.items()), dtype=np.int64).reshape(-1, 2),
    }


@pytest.mark.skipif(not has_embree(), reason="the reference was rendered with Embree")
def test_render_matches_the_reference_render_pixel_for_pixel():
    import base64
    import io

    ref = dict(np.load(io.BytesIO(base64.b64decode("".join(_REFERENCE)))))
    out = _quantised(Renderer(_reference_scene()).render(_reference_rig(), 0.5))
    # Every shading path ran: texture, shadows, both labelled kinds, the fisheye's black corners.
    assert set(np.unique(ref["instance"]).tolist()) == {0, 1, 2, 3, 4} and (ref["rgb"][1] == 0).all(axis=0).any()
    assert np.abs(out["rgb"].astype(int) - ref["rgb"]).max() <= 1
    np.testing.assert_allclose(out["depth"], ref["depth"], rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(out["semantic"], ref["semantic"])
    np.testing.assert_array_equal(out["instance"], ref["instance"])
    np.testing.assert_array_equal(out["visible"], ref["visible"])
    np.testing.assert_array_equal(out["unoccluded"], ref["unoccluded"])


@pytest.mark.skipif(not has_embree(), reason="needs embreex")
def test_reference_scene_shadows_and_backends_agree():
    scene, rig = _reference_scene(), _reference_rig()
    lit = Renderer(scene).render(rig, 0.5)
    flat = Renderer(scene, shadows=False).render(rig, 0.5)
    # Shadows darken some ground pixels and change nothing else.
    darker = (lit.rgb.sum(1) < flat.rgb.sum(1) - 0.05) & (lit.semantic == scene.class_id("road"))
    assert darker.sum() >= 5
    np.testing.assert_array_equal(lit.instance, flat.instance)
    # The numpy backend takes the general (per-ray origin) paths of the same code.
    b = Renderer(scene, backend="numpy").render(rig, 0.5)
    assert (lit.instance == b.instance).mean() > 0.99 and (lit.semantic == b.semantic).mean() > 0.99
    same = lit.instance == b.instance
    np.testing.assert_allclose(lit.depth[same], b.depth[same], atol=2e-3)


def test_shade_and_cast_with_per_ray_origins_match_render():
    scene, rig = _reference_scene(), _reference_rig()
    r = Renderer(scene)
    out = r.render(rig, 0.5)
    cam = rig.cameras[0]
    o, d = r.primary_rays(RigSpec("front", (cam,)), 0.5)
    o = np.ascontiguousarray(o)  # one origin, but given per ray: the public, general path
    hits = r.cast(o, d, 0.5)
    sem, inst = r.labels(hits)
    np.testing.assert_array_equal(inst.reshape(cam.height, cam.width), out.instance[0])
    np.testing.assert_array_equal(sem.reshape(cam.height, cam.width), out.semantic[0])
    rgb = r.shade(hits, o, d, r.camera_rays(cam)[1], r._object_poses(0.5))
    np.testing.assert_allclose(rgb.reshape(cam.height, cam.width, 3).transpose(2, 0, 1), out.rgb[0], atol=1e-6)
