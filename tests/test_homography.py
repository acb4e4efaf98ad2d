"""The homography synthesizer against analytic renders of a textured ground plane."""

import math

import pytest
import torch

from vrkit.data import Boxes3D, Frame
from vrkit.errors import ConfigError
from vrkit.rig import preset
from vrkit.testing import parametrize_with_checks
from vrkit_homography import HomographySynthesizer, ground_plane_homography, rotation_homography

SKY = 0.8


def render_ground(rig) -> torch.Tensor:
    """Exact image of the plane z = 0 with a smooth texture, and a flat sky.

    The texture fades into the sky colour with distance so that the image stays band-limited near
    the horizon; otherwise aliasing, not the warp, would dominate the error.
    """
    images = []
    for cam in rig.cameras:
        v, u = torch.meshgrid(torch.arange(cam.height, dtype=torch.float64), torch.arange(cam.width, dtype=torch.float64), indexing="ij")
        origins, dirs = cam.rays_ego(torch.stack([u, v], -1))
        t = -origins[..., 2] / dirs[..., 2]
        hit = (dirs[..., 2] < 0) & (t > 0)
        x = origins[..., 0] + t * dirs[..., 0]
        y = origins[..., 1] + t * dirs[..., 1]
        tex = torch.stack([0.5 + 0.4 * torch.sin(x * 1.3), 0.5 + 0.4 * torch.cos(y * 1.7), 0.5 + 0.2 * torch.sin(x + y)])
        fade = torch.exp(-torch.where(hit, t, torch.full_like(t, 1e9)) * dirs.norm(dim=-1) / 15.0)
        img = SKY + fade[None] * (tex - SKY)
        images.append(img)
    return torch.stack(images).float()


def psnr(a, b, mask):
    mse = ((a - b) ** 2)[mask.expand_as(a)].mean()
    return float(10 * torch.log10(1 / mse))


@pytest.fixture(scope="module")
def source_rig():
    return preset("nuscenes_front").resized(240, 112)


def frame_for(rig):
    boxes = Boxes3D.from_yaw([[12.0, 1.0, 0.8]], [[4.5, 1.9, 1.6]], [0.2], ["vehicle.car"])
    return Frame(images=render_ground(rig), rig=rig, boxes=boxes, token="t0")


@pytest.mark.parametrize("change", [{"pitch": math.radians(5)}, {"pitch": math.radians(-8)}, {"yaw": math.radians(10)}])
def test_rotation_change_matches_the_target_render(source_rig, change):
    target = source_rig.perturb(**change)
    out = HomographySynthesizer().synthesize(frame_for(source_rig), target)
    truth = render_ground(target)
    assert out.rig == target and out.valid.dtype == torch.bool
    assert out.valid.float().mean() > 0.7
    # Bilinear resampling of a smooth texture: high PSNR; sky and horizon pixels included.
    assert psnr(out.images, truth, out.valid) > 30


def test_height_change_matches_the_road_surface(source_rig):
    target = source_rig.perturb(height=0.5)
    out = HomographySynthesizer().synthesize(frame_for(source_rig), target)
    truth = render_ground(target)
    road = out.valid.clone()
    road[..., : target.cameras[0].height // 2 + 8, :] = False  # well below the horizon
    assert road.any()
    assert psnr(out.images, truth, road) > 30
    # The rotation-only mode ignores the translation: clearly worse on the road.
    rot = HomographySynthesizer(mode="rotation").synthesize(frame_for(source_rig), target)
    assert psnr(rot.images, truth, road & rot.valid) < psnr(out.images, truth, road) - 5


def test_identity_and_labels_untouched(source_rig):
    frame = frame_for(source_rig)
    out = HomographySynthesizer().synthesize(frame, source_rig)
    assert out.valid.all()
    torch.testing.assert_close(out.images, frame.images, atol=1e-5, rtol=0)
    assert out.boxes is frame.boxes


def test_pixels_without_source_are_invalid_and_black(source_rig):
    target = source_rig.perturb(yaw=math.radians(30))
    out = HomographySynthesizer().synthesize(frame_for(source_rig), target)
    invalid = ~out.valid
    assert invalid.float().mean() > 0.1  # a 30 degree turn leaves the left edge with no source
    assert out.images[invalid.expand_as(out.images)].abs().max() == 0


def test_homographies_agree_for_a_pure_rotation(source_rig):
    target = source_rig.perturb(pitch=0.1, yaw=-0.05)
    K_s, T_s = source_rig.intrinsics_tensor(torch.float64), source_rig.extrinsics_tensor(torch.float64)
    K_t, T_t = target.intrinsics_tensor(torch.float64), target.extrinsics_tensor(torch.float64)
    H_inf = rotation_homography(K_s, T_s, K_t, T_t)
    H_gnd = ground_plane_homography(K_s, T_s, K_t, T_t)
    torch.testing.assert_close(H_gnd, H_inf)


def test_batched_warp_and_target_resolution(source_rig):
    target = source_rig.perturb(pitch=0.05).resized(120, 56)
    synth = HomographySynthesizer()
    out = synth.synthesize(frame_for(source_rig), target)
    assert out.images.shape == (1, 3, 56, 120) and out.valid.shape == (1, 1, 56, 120)
    imgs = frame_for(source_rig).images[None].repeat(3, 1, 1, 1, 1)
    K = lambda r: r.intrinsics_tensor(torch.float64)[None].repeat(3, 1, 1, 1)
    T = lambda r: r.extrinsics_tensor(torch.float64)[None].repeat(3, 1, 1, 1)
    batch, valid = synth.warp(imgs, K(source_rig), T(source_rig), K(target), T(target), (56, 120))
    assert batch.shape == (3, 1, 3, 56, 120)
    torch.testing.assert_close(batch[2], out.images)


def test_bad_options_are_refused():
    with pytest.raises(ConfigError, match="mode"):
        HomographySynthesizer(mode="affine")


@parametrize_with_checks([HomographySynthesizer])
def test_vrkit_conformance(plugin, check):
    check(plugin)


def test_synthesized_images_stay_within_0_1_on_a_four_camera_rig():
    # Found by benchmarks/bench_scaling.py: bilinear weights that sum to 1 + 1 ulp lifted white
    # pixels to 1.0000001, which the runner's check of synthesized frames refuses.
    import math

    import torch

    from vrkit.data import Frame
    from vrkit.rig import RigSpec, preset
    from vrkit_homography import HomographySynthesizer

    six = preset("nuscenes_6cam")
    rig = RigSpec("four", tuple(six.camera(n) for n in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK"))).resized(176, 96)
    frame = Frame(images=torch.ones(4, 3, 96, 176), rig=rig)
    out = HomographySynthesizer().synthesize(frame, rig.perturb(pitch=math.radians(-4)))
    assert float(out.images.max()) <= 1.0 and float(out.images.min()) >= 0.0
