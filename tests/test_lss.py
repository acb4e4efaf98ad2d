"""LSS plugin: conformance, camera counts, the lifting geometry and the cached scatter pooling."""

import math

import numpy as np
import pytest
import torch

from vrkit.data import BEVGrid
from vrkit.errors import ConfigError
from vrkit.geometry.transforms import OPENCV_TO_EGO, make_transform, rotation_z
from vrkit.rig import preset
from vrkit.testing import parametrize_with_checks
from vrkit_lss import FrustumPooler, LSSModel, cell_assignment, depth_values, frustum_points, splat
from vrkit_lss.pooling import SparsePlan

GRID = BEVGrid(x=(0.0, 24.0), y=(-12.0, 12.0), resolution=1.0)


@parametrize_with_checks([LSSModel])
def test_vrkit_conformance(plugin, check):
    check(plugin)


@pytest.mark.parametrize("rig_name", ["nuscenes_front", "nuscenes_6cam"])
def test_one_and_six_cameras(rig_name):
    rig = preset(rig_name).resized(64, 32)
    model = LSSModel(grid=GRID, **LSSModel.example_options()).eval()
    n = len(rig.cameras)
    K, E = rig.intrinsics_tensor()[None], rig.extrinsics_tensor()[None]
    with torch.no_grad():
        out = model(torch.rand(2, n, 3, 32, 64), K.expand(2, -1, -1, -1), E.expand(2, -1, -1, -1))
    assert out.shape == (2, *GRID.shape)
    assert torch.isfinite(out).all()


def _front_camera(height=1.5, yaw=0.0):
    K = torch.tensor([[40.0, 0.0, 31.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    E = torch.from_numpy(make_transform(rotation_z(yaw) @ OPENCV_TO_EGO, np.array([1.0, 0.5, height])))
    return K, E


def test_lifted_feature_lands_in_the_predicted_cell():
    """A feature at a known pixel and depth is summed into exactly the cell the calibration predicts."""
    stride, (w, h) = 8, (64, 32)
    model = LSSModel(grid=GRID, stride=stride, depth=(2.0, 18.0, 2.0), channels=4, bev_channels=8).double()
    K, E = _front_camera(yaw=math.radians(20.0))
    r, c, k = 3, 5, 4  # feature row, column, depth bin
    u, v, d = c * stride + (stride - 1) / 2, r * stride + (stride - 1) / 2, 2.0 + 2.0 * k
    # By hand: the camera-frame point, then OpenCV -> ego axes, the yaw and the translation.
    p_cam = np.array([d * (u - 31.5) / 40.0, d * (v - 15.5) / 40.0, d])
    p_ego = E[:3, :3].numpy() @ p_cam + E[:3, 3].numpy()
    i_exp, j_exp = int(math.floor(p_ego[0] - 0.0)), int(math.floor(p_ego[1] + 12.0))
    assert 0 <= i_exp < 24 and 0 <= j_exp < 24 and abs(p_ego[2]) < 10

    D, fh, fw = model.num_depths, h // stride, w // stride
    depth = torch.zeros(1, 1, D, fh, fw, dtype=torch.float64)
    depth[0, 0, k, r, c] = 1.0
    context = torch.zeros(1, 1, 4, fh, fw, dtype=torch.float64)
    context[0, 0, 2, r, c] = 3.0
    bev = model.splat(depth, context, K[None, None], E[None, None], (w, h))
    assert bev.shape == (1, 4, 24, 24)
    nonzero = torch.nonzero(bev)
    assert nonzero.tolist() == [[0, 2, i_exp, j_exp]]
    assert bev[0, 2, i_exp, j_exp].item() == pytest.approx(3.0)


def test_frustum_points_depth_is_camera_z():
    K, E = _front_camera()
    pts = frustum_points(K, E, (64, 32), 8, depth_values(4.0, 10.0, 2.0))
    assert pts.shape == (3, 4, 8, 3)
    # The camera looks along ego +x from x = 1: ego x - 1 is the camera z, i.e. the depth.
    torch.testing.assert_close(pts[..., 0] - 1.0, torch.tensor([4.0, 6.0, 8.0], dtype=torch.float64)[:, None, None].expand(3, 4, 8))


def test_splat_matches_a_python_sum_and_drops_points_off_the_grid():
    gen = torch.Generator().manual_seed(0)
    points = torch.rand(200, 3, generator=gen, dtype=torch.float64) * torch.tensor([30.0, 30.0, 30.0]) - torch.tensor([3.0, 15.0, 15.0])
    feats = torch.rand(200, 3, generator=gen, dtype=torch.float64)
    src, dst = cell_assignment(points, GRID, (-10.0, 10.0))
    out = splat(feats, src, dst, 24 * 24).reshape(24, 24, 3)
    expected = torch.zeros(24, 24, 3, dtype=torch.float64)
    for p, f in zip(points, feats):
        i, j = int(math.floor(p[0])), int(math.floor(p[1] + 12))
        if 0 <= i < 24 and 0 <= j < 24 and -10 <= p[2] < 10:
            expected[i, j] += f
    torch.testing.assert_close(out, expected)


def test_pooling_is_differentiable_wrt_features_and_depth():
    model = LSSModel(grid=GRID, stride=8, depth=(2.0, 18.0, 4.0), channels=2, bev_channels=8).double()
    K, E = _front_camera()
    depth = torch.rand(1, 1, 4, 4, 8, dtype=torch.float64, requires_grad=True)
    context = torch.rand(1, 1, 2, 4, 8, dtype=torch.float64, requires_grad=True)
    fn = lambda d, c: model.splat(d, c, K[None, None], E[None, None], (64, 32))
    assert torch.autograd.gradcheck(fn, (depth, context))


def test_index_is_cached_per_calibration():
    pooler = FrustumPooler(GRID, depth_values(2.0, 18.0, 4.0), 8)
    K, E = _front_camera()
    feats = torch.rand(2, 1, 4, 4, 8, 5)
    Kb, Eb = K[None, None].expand(2, 1, 3, 3).float(), E[None, None].expand(2, 1, 4, 4).float()
    a = pooler(feats, Kb, Eb, (64, 32))
    assert (pooler.misses, pooler.hits) == (1, 1)  # the two samples share the rig
    b = pooler(feats, Kb, Eb, (64, 32))
    assert (pooler.misses, pooler.hits) == (1, 3)
    torch.testing.assert_close(a, b)
    moved = Eb.clone()
    moved[:, :, 2, 3] += 0.5
    pooler(feats, Kb, moved, (64, 32))
    assert pooler.misses == 2


def test_bad_options_are_refused():
    with pytest.raises(ConfigError, match="stride"):
        LSSModel(grid=GRID, stride=5)
    with pytest.raises(ConfigError, match="depth"):
        LSSModel(grid=GRID, depth=(10.0, 4.0, 1.0))


def test_segment_and_index_add_pooling_agree_with_gradients():
    rig = preset("nuscenes_6cam").resized(64, 32)
    K, E = rig.intrinsics_tensor(torch.float64)[None].expand(2, -1, -1, -1), rig.extrinsics_tensor(torch.float64)[None].expand(2, -1, -1, -1)
    grid = BEVGrid(x=(-20.0, 20.0), y=(-20.0, 20.0), resolution=1.0)
    feats = torch.rand(2, 6, 4, 4, 8, 3, dtype=torch.float64)
    grad = torch.rand(2, 3, 40, 40, dtype=torch.float64)
    outs = []
    for method in ("segment", "index_add"):
        x = feats.clone().requires_grad_(True)
        out = FrustumPooler(grid, depth_values(2.0, 18.0, 4.0), 8, method=method)(x, K, E, (64, 32))
        out.backward(grad)
        outs.append((out.detach(), x.grad))
    torch.testing.assert_close(outs[0][0], outs[1][0])
    torch.testing.assert_close(outs[0][1], outs[1][1])
    assert outs[0][0].abs().sum() > 0
    with pytest.raises(ConfigError, match="pooling"):
        FrustumPooler(grid, depth_values(2.0, 18.0, 4.0), 8, method="sort")


def test_no_point_on_the_grid_gives_zeros():
    K, E = _front_camera()
    behind = BEVGrid(x=(-30.0, -10.0), y=(-10.0, 10.0), resolution=1.0)  # the camera looks forward
    x = torch.rand(1, 1, 4, 4, 8, 2, requires_grad=True)
    out = FrustumPooler(behind, depth_values(2.0, 18.0, 4.0), 8)(x, K[None, None].float(), E[None, None].float(), (64, 32))
    assert out.shape == (1, 2, 20, 20) and not out.any()
    out.sum().backward()
    assert not x.grad.any()


def _two_rigs(dtype=torch.float64):
    """Two samples on different calibrations: a 6-camera rig and the same rig raised by 0.7 m."""
    rig = preset("nuscenes_6cam").resized(64, 32)
    K = rig.intrinsics_tensor(dtype)[None].expand(2, -1, -1, -1).contiguous()
    E = rig.extrinsics_tensor(dtype)[None].repeat(2, 1, 1, 1)
    E[1, :, 2, 3] += 0.7
    return K, E


@pytest.mark.parametrize("spread", [1, 3])
@pytest.mark.parametrize("resolution", [1.0, 6.0])  # 6 m cells take several 4 m-spaced bins of one pixel: matrix entries merge
def test_sparse_pooling_equals_the_outer_product_with_gradients(spread, resolution):
    K, E = _two_rigs()
    grid = BEVGrid(x=(-24.0, 24.0), y=(-24.0, 24.0), resolution=resolution)
    depth = torch.rand(2, 6, 4, 4, 8, dtype=torch.float64)
    context = torch.rand(2, 6, 3, 4, 8, dtype=torch.float64)
    grad = torch.rand(2, 3, *grid.shape[1:], dtype=torch.float64)
    results = {}
    for method in ("sparse", "segment"):
        pooler = FrustumPooler(grid, depth_values(2.0, 18.0, 4.0), 8, method=method, spread=spread)
        d, c = depth.clone().requires_grad_(True), context.clone().requires_grad_(True)
        out = pooler.pool(d, c, K, E, (64, 32))
        out.backward(grad)
        results[method] = (out.detach(), d.grad, c.grad)
        if method == "sparse":
            plan = pooler.sparse_plan(K, E, (64, 32), (4, 8))
            merged = len(plan.col) < len(plan.depth_index)
            assert merged == (resolution == 6.0)  # 4 m bins split in 3 still land in separate 1 m cells
    for a, b in zip(results["sparse"], results["segment"]):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert results["sparse"][0].abs().sum() > 0 and results["sparse"][1].abs().sum() > 0


def test_sparse_pooling_gradcheck_with_spread_and_two_calibrations():
    K, E = _two_rigs()
    grid = BEVGrid(x=(-24.0, 24.0), y=(-24.0, 24.0), resolution=6.0)
    pooler = FrustumPooler(grid, depth_values(2.0, 18.0, 4.0), 16, spread=2)
    depth = torch.rand(2, 6, 4, 2, 4, dtype=torch.float64, requires_grad=True)
    context = torch.rand(2, 6, 2, 2, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d, c: pooler.pool(d, c, K, E, (64, 32)), (depth, context))


def test_sparse_pooling_with_no_point_on_the_grid_and_in_half_precision():
    K, E = _front_camera()
    behind = BEVGrid(x=(-30.0, -10.0), y=(-10.0, 10.0), resolution=1.0)
    depth = torch.rand(1, 1, 4, 4, 8, requires_grad=True)
    context = torch.rand(1, 1, 2, 4, 8, requires_grad=True)
    out = FrustumPooler(behind, depth_values(2.0, 18.0, 4.0), 8).pool(depth, context, K[None, None].float(), E[None, None].float(), (64, 32))
    assert out.shape == (1, 2, 20, 20) and not out.any()
    out.sum().backward()
    assert not depth.grad.any() and not context.grad.any()
    # bfloat16 factors are pooled in float32 and come back in bfloat16, within bfloat16's rounding
    pooler = FrustumPooler(GRID, depth_values(2.0, 18.0, 4.0), 8)
    full = pooler.pool(depth.detach(), context.detach(), K[None, None].float(), E[None, None].float(), (64, 32))
    half = pooler.pool(depth.detach().bfloat16(), context.detach().bfloat16(), K[None, None].float(), E[None, None].float(), (64, 32))
    assert half.dtype == torch.bfloat16 and full.abs().sum() > 0
    torch.testing.assert_close(half.float(), full, rtol=2e-2, atol=2e-2)
    # under autocast (Lightning's bf16-mixed), which would cast the sparse products themselves
    d, c = depth.detach().clone().requires_grad_(True), context.detach().clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = pooler.pool(d, c, K[None, None].float(), E[None, None].float(), (64, 32))
    mixed.float().sum().backward()
    assert mixed.dtype == torch.float32 and d.grad.abs().sum() > 0 and c.grad.abs().sum() > 0
    torch.testing.assert_close(mixed, full)


def test_a_batch_sparse_plan_is_its_samples_plans_concatenated():
    K, E = _two_rigs()
    grid = BEVGrid(x=(-24.0, 24.0), y=(-24.0, 24.0), resolution=1.0)
    pooler = FrustumPooler(grid, depth_values(2.0, 18.0, 4.0), 8, spread=2)
    order = [0, 1, 1, 0]
    plan = pooler.sparse_plan(K[order], E[order], (64, 32), (4, 8))
    # the same plan sorted from scratch over the whole batch
    src, dst = pooler.batch_index(K[order], E[order], (64, 32), 6 * 4 * 32)
    direct = SparsePlan.build(src, dst, 4, 32, 4 * 6 * 32, 4, grid.shape[1] * grid.shape[2], unique_points=False)
    for name in ("depth_index", "entry_of_point", "crow", "col", "t_order", "t_crow", "t_col", "cell_batch", "cell_index"):
        torch.testing.assert_close(getattr(plan, name), getattr(direct, name), msg=name)
    assert (plan.pixels, plan.batch, plan.unique_points) == (direct.pixels, 4, False)
    # a valid CSR matrix and transpose (torch checks the invariants on request)
    values = torch.rand(len(plan.col), dtype=torch.float64)
    torch.sparse_csr_tensor(plan.crow, plan.col, values, (plan.occupied, plan.pixels), check_invariants=True)
    torch.sparse_csr_tensor(plan.t_crow, plan.t_col, values[plan.t_order], (plan.pixels, plan.occupied), check_invariants=True)


def test_sparse_plans_are_cached_per_calibration_and_bounded():
    K, E = _front_camera()
    pooler = FrustumPooler(GRID, depth_values(2.0, 18.0, 4.0), 8, cache_size=3)
    depth, context = torch.rand(2, 1, 4, 4, 8), torch.rand(2, 1, 5, 4, 8)
    Kb, Eb = K[None, None].expand(2, 1, 3, 3).float(), E[None, None].expand(2, 1, 4, 4).float()
    a = pooler.pool(depth, context, Kb, Eb, (64, 32))
    assert (pooler.misses, pooler.hits) == (1, 1)  # the two samples share the rig
    b = pooler.pool(depth, context, Kb, Eb, (64, 32))
    assert (pooler.misses, pooler.hits) == (1, 3)  # the batch's plan, found whole
    torch.testing.assert_close(a, b)
    for k in range(5):  # new calibrations every batch, as under extrinsic augmentation
        moved = Eb.clone()
        moved[:, :, 2, 3] += 0.1 * (k + 1)
        pooler.pool(depth, context, Kb, moved, (64, 32))
    assert pooler.misses == 6 and len(pooler._sample_plans) == 3
