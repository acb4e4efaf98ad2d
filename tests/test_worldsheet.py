"""The lattice-mesh synthesizers (``worldsheet``, ``mesh``): conformance, known answers, losses."""

import math

import numpy as np
import pytest
import torch

from vrkit.data import Frame
from vrkit.errors import ConfigError, DataError
from vrkit.rig import preset
from vrkit.testing import BoringDataset, check_view_synthesizer
from vrkit_homography import HomographySynthesizer
from vrkit_worldsheet import DepthMeshSynthesizer, WorldsheetSynthesizer, semantic_depth_masks
from vrkit_worldsheet.losses import combine_errors, photometric_error, ssim
from vrkit_worldsheet.training import SequenceTriplets, WorldsheetModule, _collate


def ground_world(rig):
    """Exact images and depth of the textured plane z = 0 (sky above: depth 0)."""
    images, depths = [], []
    for cam in rig.cameras:
        uv = cam.pixel_grid(torch.float64)
        origins, dirs = cam.rays_ego(uv)
        t = -origins[..., 2] / dirs[..., 2]
        hit = (dirs[..., 2] < 0) & (t > 0) & (t < 150)
        x, y = origins[..., 0] + t * dirs[..., 0], origins[..., 1] + t * dirs[..., 1]
        tex = torch.stack([0.5 + 0.4 * torch.sin(x * 1.1), 0.5 + 0.4 * torch.cos(y * 1.3), 0.5 + 0.2 * torch.sin(x + y)])
        images.append(torch.where(hit, tex, torch.full_like(tex, 0.8)))
        z_cam = t * cam.model.unproject(uv)[..., 2]  # camera z of the hit along the unit ray
        depths.append(torch.where(hit, z_cam, torch.zeros_like(z_cam))[None])
    return torch.stack(images).float(), torch.stack(depths).float()


@pytest.fixture(scope="module")
def rig():
    return preset("nuscenes_front").resized(96, 48)


def test_mesh_conformance():
    check_view_synthesizer(DepthMeshSynthesizer)


@pytest.mark.slow
def test_worldsheet_conformance():
    check_view_synthesizer(WorldsheetSynthesizer)


def test_depth_mesh_of_the_ground_matches_the_ground_homography(rig):
    images, depth = ground_world(rig)
    frame = Frame(images=images, rig=rig, depth=depth, token="g")
    target = rig.perturb(height=0.4, pitch=math.radians(-3))
    out = DepthMeshSynthesizer(cell=3, fallback="far", far=1000.0).synthesize(frame, target)
    ref = HomographySynthesizer(mode="ground").synthesize(frame, target)
    truth, true_depth = ground_world(target)
    road = out.valid & ref.valid & (true_depth > 0) & (true_depth < 30)
    road[..., : target.cameras[0].height // 2 + 6, :] = False
    assert road.sum() > 500
    err_mesh = (out.images - truth).abs()[road.expand_as(truth)].mean()
    err_ref = (ref.images - truth).abs()[road.expand_as(truth)].mean()
    assert err_mesh < 0.02 and err_mesh < 2 * err_ref + 0.005
    # Rendered depth is the true depth of the ground in the target camera.
    rel = ((out.depth - true_depth).abs() / true_depth.clamp_min(1e-3))[road]
    assert float(rel.median()) < 0.01


def test_depth_mesh_sources_and_fallbacks(rig):
    images, depth = ground_world(rig)
    lidar = torch.where(torch.rand_like(depth) < 0.2, depth, torch.zeros_like(depth))
    frame = Frame(images=images, rig=rig, lidar_depth=lidar, token="l")
    synth = DepthMeshSynthesizer(cell=6, source="lidar")
    d, _ = synth.lattice(frame)
    dense, _ = DepthMeshSynthesizer(cell=6, source="depth", fallback="ground").lattice(frame.replace(depth=depth))
    low = dense < 20  # near road: lidar cells average close to the true depth
    assert ((d - dense).abs()[low] / dense[low]).median() < 0.1
    with pytest.raises(DataError, match="needs depth"):
        DepthMeshSynthesizer(fallback="error").lattice(Frame(images=images, rig=rig, token="x"))
    # The ground prior alone (no depth) already gives the road: equal to the dense mesh below the horizon.
    prior, _ = DepthMeshSynthesizer(cell=6, fallback="ground").lattice(Frame(images=images, rig=rig, token="x"))
    torch.testing.assert_close(prior[low], dense[low], rtol=0.05, atol=0.05)
    with pytest.raises(ConfigError, match="source"):
        DepthMeshSynthesizer(source="radar")


def test_triplets_pose_and_masks():
    frames = BoringDataset(num_frames=3).frames("train")
    sky = lambda f: (torch.zeros_like(f.images[:, :1], dtype=torch.bool), None)
    data = SequenceTriplets(frames, sky)
    assert [it[0] for it in data.items] == [0, 1, 2]  # ends reuse their one neighbour
    item = data[1]
    # The ego moves 1 m forward per frame; the front camera looks forward (camera +z):
    # a point seen by frame 0's camera is 1 m nearer to frame 1's.
    T_prev = item["source_to_target"][0, 0]
    torch.testing.assert_close(T_prev[:3, 3], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64), atol=1e-2, rtol=0)
    assert item["sources"].shape == (2, 1, 3, 32, 64) and not item["has_lidar"]
    with pytest.raises(DataError, match="neighbour"):
        SequenceTriplets([frames[0].replace(neighbours={})], sky)


def test_semantic_masks_from_the_builtin_ids(rig):
    sem = torch.zeros(1, 1, 48, 96, dtype=torch.int64)
    sem[..., 30:, :] = 1  # road
    sem[..., 30:40, 10:20] = 9  # a car
    depth = torch.full((1, 1, 48, 96), 30.0)
    depth[..., 30:40, 10:15] = 5.0  # its near half
    f = Frame(images=torch.rand(1, 3, 48, 96), rig=rig, semantics=sem, depth=depth, token="s")
    sky, ignore = semantic_depth_masks(f)
    assert sky[..., :30, :].all() and not sky[..., 30:, :].any()
    assert ignore.sum() == 50 and ignore[..., 30:40, 10:15].all()


def test_loss_pieces():
    x = torch.rand(2, 3, 16, 20)
    torch.testing.assert_close(ssim(x, x), torch.ones_like(x), atol=1e-4, rtol=0)
    assert photometric_error(x, x, True).abs().max() < 1e-4
    errors = torch.tensor([[[[0.2]], [[0.6]]]])
    valid = torch.tensor([[[[True]], [[True]]]])
    assert combine_errors(errors, valid, True)[0].item() == pytest.approx(0.2)
    assert combine_errors(errors, valid, False)[0].item() == pytest.approx(0.4)
    only_second = torch.tensor([[[[False]], [[True]]]])
    assert combine_errors(errors, only_second, True)[0].item() == pytest.approx(0.6)


def _module(**switches):
    synth = WorldsheetSynthesizer(rows=4, cols=7, width=8, **switches)
    frames = BoringDataset(num_frames=3).frames("train")
    data = SequenceTriplets(frames, synth.depth_masks)
    for i in range(len(data)):
        data._rig_index(data.frames[data.items[i][0]].rig)
    return WorldsheetModule(synth, data.rigs), _collate([data[0], data[1]])


def test_automasking_ignores_a_static_camera():
    module, batch = _module(automask=True, lidar=False)
    # Neighbours identical to frame n (car standing still): every pixel is explained unwarped.
    batch = dict(batch, sources=batch["target"][:, None].repeat(1, 2, 1, 1, 1, 1))
    assert module.losses(batch)["photo"].item() < 1e-6  # only ties broken by the 1e-5 noise survive
    module, _ = _module(automask=False, lidar=False)
    assert module.losses(batch)["photo"].item() > 1e-3


def test_lidar_supervision_switch_and_gradients():
    module, batch = _module(lidar=True)
    lidar = torch.zeros_like(batch["lidar_t"])
    lidar[..., ::3, ::3] = 8.0
    batch = dict(batch, lidar_t=lidar, lidar_s=lidar[:, None].repeat(1, 2, 1, 1, 1, 1), has_lidar=torch.tensor([True, True]))
    out = module.losses(batch)
    assert out["depth_direct"] > 0 and out["depth_rendered"] > 0
    out["loss"].backward()
    head = module.net.head[-1].weight.grad
    assert head is not None and head.abs().sum() > 0
    module, _ = _module(lidar=False)
    assert "depth_direct" not in module.losses(batch)


def test_state_from_other_options_is_refused():
    a = WorldsheetSynthesizer(rows=4, cols=7, width=8)
    b = WorldsheetSynthesizer(rows=5, cols=7, width=8)
    with pytest.raises(ConfigError, match="rows"):
        b.load_state_dict(a.state_dict())
    with pytest.raises(ConfigError, match="prior"):
        WorldsheetSynthesizer(prior="sky")


def test_fisheye_source_to_rectified_pinhole_target():
    """The paper's set-up: a 120 deg f-theta source re-rendered into a narrower pinhole camera."""
    from vrkit.rig import RigSpec
    from vrkit.rig.models import PinholeModel

    fish = preset("drivesim_ftheta_front").resized(128, 72)
    images, depth = ground_world(fish)
    valid = torch.stack([c.fov_mask() for c in fish.cameras])[:, None]
    frame = Frame(images=images, rig=fish, depth=depth, valid=valid, token="f")
    cam = fish.cameras[0]
    f = 64 / math.tan(math.radians(25))  # 50 deg horizontal field of view at 128 px
    pin = cam.with_model(PinholeModel(f, f, 63.5, 35.5), 128, 72).perturbed(height=0.3)
    target = RigSpec("pinhole50", (pin,))
    out = DepthMeshSynthesizer(cell=3, fallback="far", far=1000.0).synthesize(frame, target)
    truth, true_depth = ground_world(target)
    # Near road only: farther away the point-sampled texture aliases in both images.
    road = out.valid & (true_depth > 0) & (true_depth < 10)
    assert road.float().mean() > 0.1
    assert (out.images - truth).abs()[road.expand_as(truth)].mean() < 0.015


def test_the_runner_fits_on_sequences_and_transforms_with_depth(tmp_path, one_torch_thread):
    """Through `vrkit run`: the fit stage gets frames with neighbours and lidar, the mesh synthesizer
    gets the renderer's depth (prepared data keeps neither)."""
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.runner import execute, stage_folders
    from vrkit.prepared import load_prepared

    recipe_file = tmp_path / "ws.yaml"
    recipe_file.write_text("""
name: ws
data:
  adapter: procedural
  options: {scenes: {train: 1, test: 1}, frames_per_scene: 3, image_size: [64, 32], blocks: 1, moving_vehicles: 3,
            pedestrians: 0, lidar: true, lidar_azimuth_steps: 128}
rigs:
  source: {preset: nuscenes_front, resize: [64, 32]}
  targets: [{perturb: {height: 0.4}}]
grid: {x: [0, 16], y: [-8, 8], resolution: 1.0}
model: {name: lss, options: {stride: 8, depth: [2.0, 18.0, 4.0], channels: 8, bev_channels: 8}}
synthesizers:
  worldsheet: {name: worldsheet, options: {rows: 5, cols: 9, width: 8, batch_size: 2, max_steps: 2}}
  mesh: {name: mesh, options: {cell: 8, source: depth}}
experiments:
  - {kind: nvs, synthesizer: worldsheet, fractions: [1.0]}
  - {kind: nvs, synthesizer: mesh, fractions: [1.0]}
train: {max_steps: 1, batch_size: 2}
trainer: {enable_progress_bar: false, accelerator: cpu}
outputs: {examples: 1, plots: false, html: false}
""")
    recipe = load_recipe(recipe_file)
    plan = build_plan(recipe)
    out = tmp_path / "out"
    execute(plan.select(["fit/*", "transform/*"], with_deps=True), recipe, out, quiet=True)
    folders = stage_folders(plan, out)
    assert (folders["fit/worldsheet"] / "synthesizer.pt").is_file()
    for name in ("worldsheet", "mesh"):
        made = load_prepared(folders[f"transform/{name}/height+0.40/1"])
        assert len(made["images"]) == 3 and made["valid"] is not None and made["valid"].float().mean() > 0.3, name
