"""Known answer: the same images with the camera moved forward by whole cells move LSS's BEV output.

A pure forward translation of a level camera moves every lifted point by the translation, so with
the correct extrinsics the pooled BEV features move by exactly that many cells; a translation-
equivariant BEV encoder then moves its output by the same amount. The compact LSS once broke this
(issue 14): with 1 m depth bins on 0.5 m cells the splat filled every second row only, and the
strided encoder (total stride 4) is exactly equivariant to shifts of 4 cells only, so a trained
model lost its IoU at +0.5, +1.0 and +1.5 m but not at +2.0 m.

Geometry: the paper recipes' ratio (1 m bins, 0.5 m cells), the nuScenes CAM_FRONT position, a
narrow camera (f = 320 px on 128 px) so that neighbouring rays are < 1 cell apart up to 20 m and
only the depth axis can leave gaps. "Interior" drops MARGIN cells at the near and far end, beyond
which borders (zero padding, the frustum's first and last bins) reach.
"""

import numpy as np
import pytest
import torch

from vrkit.data import BEVGrid
from vrkit.geometry.transforms import OPENCV_TO_EGO, make_transform
from vrkit_lss import LSSModel

GRID = BEVGrid(x=(0.0, 32.0), y=(-8.0, 8.0), resolution=0.5)  # 64 x 32 cells
W, H, F = 128, 64, 320.0
OPTIONS = dict(stride=8, depth=(4.0, 32.0, 1.0), channels=8, bev_channels=8)  # other options: the defaults
MARGIN = 20  # cells: half the encoder's receptive field (~40 cells); k = 4 below is exact beyond it
#: Bound on |out_k - shift(out_0)| / |out_0 - mean(out_0)| over the interior, per shift k (cells);
#: see test_bev_output_moves_with_the_camera for where the numbers come from.
TOLERANCE = {1: 0.015, 2: 0.003, 3: 0.015, 4: 1e-5}


def _calibration(forward: float = 0.0):
    K = torch.tensor([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
    E = torch.from_numpy(make_transform(OPENCV_TO_EGO, np.array([1.701 + forward, 0.016, 1.511]))).float()
    return K[None, None], E[None, None]


def _interior_pair(moved: torch.Tensor, base: torch.Tensor, k: int):
    """``moved`` rows ``i`` against ``base`` rows ``i - k``, both away from the grid's ends."""
    x = base.shape[2]
    return moved[:, :, k + MARGIN : x - MARGIN], base[:, :, MARGIN : x - MARGIN - k]


def _model(seed: int = 0, **options) -> LSSModel:
    torch.manual_seed(seed)
    return LSSModel(GRID, **{**OPTIONS, **options}).eval()


@pytest.mark.parametrize("k", [1, 2, 3, 4])
@pytest.mark.parametrize("spread", [1, 2])
def test_pooled_features_move_exactly(k, spread):
    """The splat is exactly equivariant (1 m bins spread or not): a k-cell move gives the same sums k rows on."""
    model = _model(depth_spread=spread)
    torch.manual_seed(1)
    depth = torch.rand(1, 1, model.num_depths, H // 8, W // 8).softmax(2)
    context = torch.randn(1, 1, model.channels, H // 8, W // 8)
    base = model.splat(depth, context, *_calibration(), (W, H))
    moved = model.splat(depth, context, *_calibration(0.5 * k), (W, H))
    a, b = _interior_pair(moved, base, k)
    assert b.abs().sum() > 0
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_spread_splat_fills_every_row_along_the_ray():
    """``depth_spread=2``: every interior row gets the same share of a ray's features (no period-2 gaps).

    With uniform depth and unit context each depth bin puts mass 1 per pixel on the grid; spread
    over its 1 m interval, each 0.5 m row holds exactly half a bin of every pixel, so the row sums
    are equal (to float rounding). One point per bin (``depth_spread=1``) leaves every second row
    empty, in a phase set by the camera's x (the splat half of issue 14's defect; the default
    anti-aliased encoder makes the model robust to it, test_bev_output_moves_with_the_camera).
    """
    model = _model(depth_spread=2)
    depth = torch.full((1, 1, model.num_depths, H // 8, W // 8), 1.0 / model.num_depths)
    context = torch.ones(1, 1, model.channels, H // 8, W // 8)
    bev = model.splat(depth, context, *_calibration(), (W, H))
    # Rows 10 .. 38 (5 .. 19.5 m): past the first bin's interval, before the narrow frustum leaves the grid's sides.
    rows = bev[0, 0].sum(1)[10:39]
    torch.testing.assert_close(rows, rows.mean().expand_as(rows), rtol=1e-5, atol=0)


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_bev_output_moves_with_the_camera(k):
    """The model's logits follow a k-cell forward move of the camera (random init, same random image).

    k = 4 is a multiple of the encoder's total stride: exact up to float32 rounding (1e-5). For
    k = 1, 2, 3 a strided encoder cannot be exactly equivariant, so TOLERANCE is a stated bound.
    Relative errors measured over seeds 0-7 (scratch script, issue 14):

    ====================================  =============  ===============
    encoder / splat                       k = 1 or 3     k = 2
    ====================================  =============  ===============
    plain stride 2, 1 point per bin       0.050 - 0.29   0.0054 - 0.038
    plain stride 2, ``depth_spread=2``    0.013 - 0.041  0.0084 - 0.025
    anti-aliased (default)                0.0015-0.0045  0.0003 - 0.0009
    ====================================  =============  ===============

    The bounds sit about 3x above the worst default case and 3x (k odd) / 1.8x (k = 2) below
    the best plain-encoder case. Trained (vehicle IoU, paper recipe sizes, one seed) the plain
    encoder scored 0.29 at the source rig, 0.02 / 0.09 / 0.03 at +0.5 / 1.0 / 1.5 m and 0.28 at
    +2.0 m; the anti-aliased one 0.30, 0.30 / 0.32 / 0.29, 0.29.
    """
    for seed in range(4):
        model = _model(seed)
        torch.manual_seed(100 + seed)
        image = torch.rand(1, 1, 3, H, W)
        with torch.no_grad():
            base = model(image, *_calibration())
            moved = model(image, *_calibration(0.5 * k))
        a, b = _interior_pair(moved, base, k)
        err = float((a - b).norm() / (b - b.mean()).norm())
        bound = TOLERANCE[k]
        assert err <= bound, f"seed {seed}: a {k}-cell move of the camera changed the interior logits by {err:.4f} (> {bound})"


def test_spread_pooling_methods_agree_with_gradients():
    """``depth_spread=2`` feeds each feature row to two cells: segment sum and index_add agree, backward too."""
    torch.manual_seed(2)
    K, E = _calibration(0.25)
    x = torch.randn(2, 1, 28, H // 8, W // 8, 3, dtype=torch.float64, requires_grad=True)
    g = torch.randn(2, 3, *GRID.shape[1:], dtype=torch.float64)
    outs, grads = [], []
    for method in ("segment", "index_add"):
        pooler = LSSModel(GRID, **OPTIONS, depth_spread=2, pooling=method).pooler
        out = pooler(x, K.double().expand(2, -1, -1, -1), E.double().expand(2, -1, -1, -1), (W, H))
        (grad,) = torch.autograd.grad((out * g).sum(), x)
        outs.append(out)
        grads.append(grad)
    torch.testing.assert_close(outs[0], outs[1])
    torch.testing.assert_close(grads[0], grads[1])
    assert grads[0].abs().sum() > 0
