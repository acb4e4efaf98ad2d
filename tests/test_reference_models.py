"""The reference LSS and CVT variants: official key layouts, strict loading, refusals, known answers.

No official code is in this repository. ``tests/fixtures/official_checkpoints/*.keys`` list the key
names, shapes and dtypes of the state dicts the official codes build (facts read off their
models); the checkpoints below are written from those listings with seeded random values.
"""

from __future__ import annotations

import functools
from pathlib import Path

import pytest
import torch

from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError, DataError
from vrkit.geometry.official import (
    cvt_bev_to_vrkit,
    cvt_view_matrix,
    from_cvt_calibration,
    from_lss_calibration,
    to_cvt_calibration,
    to_lss_calibration,
    vrkit_bev_to_cvt,
)
from vrkit.geometry.transforms import OPENCV_TO_EGO, rotation_z
from vrkit.testing import bev_inputs, parametrize_with_checks
from vrkit.training import load_weights
from vrkit_cvt import CVTModel
from vrkit_lss import LSSModel
from vrkit_lss.reference import reference_cells, reference_frustum

FIXTURES = Path(__file__).parent / "fixtures" / "official_checkpoints"
GRID = BEVGrid()  # the papers' grid: +-50 m at 0.5 m, 200 x 200


def official_listing(name: str) -> list[tuple[str, tuple[int, ...], str]]:
    rows = []
    for line in (FIXTURES / f"{name}.keys").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape, dtype = line.split("\t")
        rows.append((key, tuple(int(v) for v in shape.strip("()").split(",") if v.strip()), dtype))
    return rows


def official_lss_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """A state dict keyed as an official ``model525000.pt``, random values, the default grid's geometry."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape, dtype in official_listing("lss"):
        if dtype == "int64":
            state[key] = torch.randint(0, 100, shape, generator=gen)
        else:
            state[key] = 0.05 * torch.randn(shape, generator=gen)
        if key.endswith("running_var"):
            state[key] = state[key].abs() + 0.5
    # The official grid and frustum, from the official configuration (xbound, dbound, final_dim).
    state["dx"] = torch.tensor([0.5, 0.5, 20.0])
    state["bx"] = torch.tensor([-49.75, -49.75, 0.0])
    state["nx"] = torch.tensor([200, 200, 1])
    xs = torch.linspace(0, 351, 22)
    ys = torch.linspace(0, 127, 8)
    ds = torch.arange(4.0, 45.0, 1.0)
    state["frustum"] = torch.stack(torch.broadcast_tensors(xs.view(1, 1, 22), ys.view(1, 8, 1), ds.view(41, 1, 1)), -1)
    return state


def official_cvt_checkpoint(seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape, dtype in official_listing("cvt"):
        state[key] = torch.randint(0, 100, shape, generator=gen) if dtype == "int64" else 0.05 * torch.randn(shape, generator=gen)
        if key.endswith("running_var"):
            state[key] = state[key].abs() + 0.5
    return {"state_dict": state, "epoch": 3, "global_step": 50000, "pytorch-lightning_version": "1.6.2"}


# -- the official layouts ---------------------------------------------------------------------------


def test_lss_reference_has_the_official_state_dict():
    own = LSSModel(grid=GRID, variant="reference").state_dict()
    listing = official_listing("lss")
    assert list(own) == [k for k, _, _ in listing]
    for key, shape, dtype in listing:
        assert tuple(own[key].shape) == shape and str(own[key].dtype).replace("torch.", "") == dtype, key


def test_cvt_reference_has_the_official_state_dict_under_backbone():
    own = CVTModel(grid=GRID, variant="reference").state_dict()
    listing = official_listing("cvt")
    assert ["backbone." + k for k in own] == [k for k, _, _ in listing]
    for key, shape, _ in listing:
        assert tuple(own[key[len("backbone."):]].shape) == shape, key
    # The code's two scales, not its docstring's: blocks 0-10 only, about 1.08 M parameters.
    assert sum(p.numel() for p in CVTModel(grid=GRID, variant="reference").parameters()) == pytest.approx(1.08e6, rel=0.01)


def test_an_official_lss_checkpoint_loads_strictly(tmp_path):
    state = official_lss_state()
    path = tmp_path / "model525000.pt"
    torch.save(state, path)
    model = load_weights(LSSModel(grid=GRID, variant="reference"), path, expected="lss")
    own = model.state_dict()
    assert set(own) == set(state)
    assert all(torch.equal(own[k], state[k]) for k in state)


def test_an_official_cvt_lightning_checkpoint_loads_strictly(tmp_path):
    ckpt = official_cvt_checkpoint()
    path = tmp_path / "cvt_nuscenes_vehicles_50k.ckpt"
    torch.save(ckpt, path)
    model = load_weights(CVTModel(grid=GRID, variant="reference"), path, expected="cvt")
    own = model.state_dict()
    assert all(torch.equal(own[k[len("backbone."):]], v) for k, v in ckpt["state_dict"].items())


# -- refusals ---------------------------------------------------------------------------------------


def test_compact_weights_are_refused_by_the_reference_variant_naming_the_variant_that_fits(tmp_path):
    path = tmp_path / "compact.pt"
    torch.save(LSSModel(grid=GRID).state_dict(), path)
    with pytest.raises(DataError) as err:
        load_weights(LSSModel(grid=GRID, variant="reference"), path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg
    assert "missing (first dx)" in msg and "unexpected (first backbone." in msg
    assert "'variant': 'compact'" in msg


def test_an_official_checkpoint_is_refused_by_the_compact_variant_naming_the_reference(tmp_path):
    path = tmp_path / "model525000.pt"
    torch.save(official_lss_state(), path)
    with pytest.raises(DataError, match=r"'variant': 'reference', 'image_size': \[352, 128\]"):
        load_weights(LSSModel(grid=GRID), path)
    cvt = tmp_path / "cvt.ckpt"
    torch.save(official_cvt_checkpoint(), cvt)
    with pytest.raises(DataError, match=r"these weights fit model options \{'variant': 'reference', 'center_head': True\}"):
        load_weights(CVTModel(grid=GRID), cvt)


def test_a_cvt_checkpoint_without_the_center_head_names_the_option(tmp_path):
    ckpt = official_cvt_checkpoint()
    for k in ("backbone.to_logits.3.weight", "backbone.to_logits.3.bias"):
        ckpt["state_dict"][k] = ckpt["state_dict"][k][:1]
    path = tmp_path / "bev_only.ckpt"
    torch.save(ckpt, path)
    with pytest.raises(DataError, match=r"to_logits.3.weight has shape \[1, 64, 1, 1\].*'center_head': False"):
        load_weights(CVTModel(grid=GRID, variant="reference"), path)
    model = load_weights(CVTModel(grid=GRID, variant="reference", center_head=False), path)
    assert model.to_logits[3].weight.shape[0] == 1


def test_a_checkpoint_of_another_grid_is_refused_by_its_grid_state(tmp_path):
    path = tmp_path / "model525000.pt"
    torch.save(official_lss_state(), path)
    other = BEVGrid(x=(-40.0, 40.0), y=(-40.0, 40.0), resolution=0.5)  # 160 x 160
    with pytest.raises(DataError, match=r"checkpoint bx = \[-49.75, -49.75, 0.0\] but the recipe's grid gives \[-39.75"):
        load_weights(LSSModel(grid=other, variant="reference"), path)


def test_options_of_the_other_variant_are_refused():
    with pytest.raises(ConfigError, match="option 'bev_channels' does not apply to variant 'reference'"):
        LSSModel(grid=GRID, variant="reference", bev_channels=8)
    with pytest.raises(ConfigError, match="option 'pretrained' does not apply to variant 'compact'"):
        CVTModel(grid=GRID, pretrained=True)
    with pytest.raises(ConfigError, match="unknown variant 'official'"):
        LSSModel(grid=GRID, variant="official")
    with pytest.raises(ConfigError, match="divisible by 8"):
        LSSModel(grid=BEVGrid(x=(0.0, 10.0), y=(-5.0, 5.0), resolution=1.0), variant="reference")


# -- pretrained trunks --------------------------------------------------------------------------------


def _library_weights(name: str, path: Path, seed: int) -> dict[str, torch.Tensor]:
    from efficientnet_pytorch import EfficientNet

    torch.manual_seed(seed)
    state = EfficientNet.from_name(name).state_dict()
    torch.save(state, path)
    return state


def test_pretrained_trunk_weights_load_from_a_local_file(tmp_path):
    b0 = _library_weights("efficientnet-b0", tmp_path / "b0.pth", seed=3)
    lss = LSSModel(grid=GRID, variant="reference", pretrained=str(tmp_path / "b0.pth"))
    trunk = lss.camencode.trunk.state_dict()
    assert all(torch.equal(trunk[k], v) for k, v in b0.items())
    b4 = _library_weights("efficientnet-b4", tmp_path / "b4.pth", seed=4)
    cvt = CVTModel(grid=GRID, variant="reference", pretrained=str(tmp_path / "b4.pth"))
    layers = cvt.encoder.backbone.layers
    assert torch.equal(layers[0][0].weight, b4["_conv_stem.weight"])
    assert torch.equal(layers[1][0]._depthwise_conv.weight, b4["_blocks.0._depthwise_conv.weight"])
    assert torch.equal(layers[3][3]._project_conv.weight, b4["_blocks.10._project_conv.weight"])  # block 10: the last one kept


def test_a_wrong_pretrained_file_is_refused_in_one_line(tmp_path):
    _library_weights("efficientnet-b4", tmp_path / "b4.pth", seed=0)
    with pytest.raises(DataError, match=r"b4.pth: not efficientnet-b0 weights") as err:
        LSSModel(grid=GRID, variant="reference", pretrained=str(tmp_path / "b4.pth"))
    assert "\n" not in str(err.value)
    with pytest.raises(DataError, match="weights file not found"):
        LSSModel(grid=GRID, variant="reference", pretrained=str(tmp_path / "none.pth"))


# -- known answers: geometry --------------------------------------------------------------------------


def test_the_reference_frustum_spans_the_image_corners():
    f = reference_frustum((352, 128), 16, torch.arange(4.0, 45.0, 1.0))
    assert f.shape == (41, 8, 22, 3)
    assert f[0, 0, 1, 0].item() == pytest.approx(351 / 21) and f[0, 1, 0, 1].item() == pytest.approx(127 / 7)
    assert f[-1, -1, -1].tolist() == [351.0, 127.0, 44.0]


def test_reference_cells_truncate_toward_zero():
    dx, bx, nx = torch.tensor([0.5, 0.5, 20.0]), torch.tensor([-49.75, -49.75, 0.0]), torch.tensor([200, 200, 1])
    points = torch.tensor([
        [-50.3, 0.1, 0.0],   # 0.3 m below the grid: trunc(-0.6) = 0, kept in cell 0 (floor would drop it)
        [-50.6, 0.1, 0.0],   # more than a cell below: dropped
        [49.9, 0.1, 0.0],    # last cell
        [50.0, 0.1, 0.0],    # the upper bound itself: dropped
        [0.1, -50.2, -25.0],  # trunc keeps y = -50.2 and z = -25 (trunc((z + 10) / 20) = trunc(-0.75) = 0)
    ])
    idx, cells = reference_cells(points, dx, bx, nx)
    got = dict(zip(idx.tolist(), cells.tolist()))
    assert got == {0: 0 * 200 + 100, 2: 199 * 200 + 100, 4: 100 * 200 + 0}


def test_a_forward_camera_lifts_its_principal_ray_into_the_cells_ahead():
    """Camera 1.2 m ahead of the ego origin at 1.5 m, looking forward, principal point on a frustum sample.

    Its depth-d point is at (1.2 + d, 0.1), 0.2 m into cell (102 + 2 d, 100), clear of the cell
    boundaries, where float32 rounding decides (as it does in the official code)."""
    model = LSSModel(grid=GRID, variant="reference")
    cx, cy = 11 * 351 / 21, 4 * 127 / 7  # frustum column 11, row 4
    K = torch.tensor([[[200.0, 0, cx], [0, 200.0, cy], [0, 0, 1]]])
    E = torch.eye(4)[None].clone()
    E[0, :3, :3] = torch.from_numpy(OPENCV_TO_EGO).float()
    E[0, :3, 3] = torch.tensor([1.2, 0.1, 1.5])
    point_index, cell_index = model.pooler.assign(K, E, (352, 128))
    cells = dict(zip(point_index.tolist(), cell_index.tolist()))
    for k, d in enumerate(range(4, 45)):
        p = (k * 8 + 4) * 22 + 11  # [D, h, w] flat index of (depth k, row 4, column 11)
        assert cells[p] == (102 + 2 * d) * 200 + 100, d


def test_a_forward_translation_of_the_rig_shifts_the_reference_lss_bev_features_exactly():
    """4 m forward is 8 cells: the splatted features move by exactly 8 cells.

    (The published BEV encoder after them is not translation-equivariant: its ``align_corners``
    upsampling maps 25 -> 100 cells with a step of 99/24, so its output does not move rigidly.)
    """
    torch.manual_seed(0)
    model = LSSModel(grid=GRID, variant="reference").eval()
    images, K, E = bev_inputs(1, 6, 128, 352, seed=1)
    K = K.clone()
    K[..., 0, 0] = K[..., 1, 1] = 200.0
    moved = E.clone()
    moved[..., 0, 3] += 4.0
    with torch.no_grad():
        depth, context = model.lift(images)
        base, shifted = (model.splat(depth, context, K, e, (352, 128)) for e in (E, moved))
    assert (base.abs().sum(1) > 0).sum() > 500
    assert torch.equal(shifted[..., 8:, :], base[..., :-8, :])
    assert not shifted[..., :8, :].any()


def test_the_cvt_queries_stand_for_the_official_ego_positions():
    model = CVTModel(grid=GRID, variant="reference")
    g = model.encoder.bev_embedding.grid  # [3, 25, 25]: row 0 is the far front, column 0 the far left
    assert g.shape == (3, 25, 25)
    assert g[:, 0, 0].tolist() == pytest.approx([50.0, 50.0, 1.0])
    assert g[:, -1, -1].tolist() == pytest.approx([-50.0, -50.0, 1.0])
    assert g[:, 12, 0].tolist() == pytest.approx([0.0, 50.0, 1.0])
    assert cvt_view_matrix(GRID) == [[0.0, -2.0, 100.0], [-2.0, 0.0, 100.0], [0.0, 0.0, 1.0]]


def test_the_cvt_bev_layout_converts_to_vrkit_cells():
    x, y = 20.1, 10.3  # ego metres
    V = torch.tensor(cvt_view_matrix(GRID))
    col, row, _ = (V @ torch.tensor([x, y, 1.0])).tolist()
    cvt = torch.zeros(1, 200, 200)
    cvt[0, int(row), int(col)] = 1.0
    i, j, inside = GRID.cell_index(torch.tensor([x, y]))
    assert inside and cvt_bev_to_vrkit(cvt)[0, int(i), int(j)] == 1.0
    assert torch.equal(vrkit_bev_to_cvt(cvt_bev_to_vrkit(cvt)), cvt)


def test_the_reference_cvt_treats_cameras_as_a_set_and_samples_independently():
    torch.manual_seed(0)
    model = CVTModel(grid=BEVGrid(x=(-16.0, 16.0), y=(-16.0, 16.0), resolution=1.0), variant="reference").eval()
    images, K, E = bev_inputs(2, 3, 64, 96, seed=2)
    with torch.no_grad():
        out = model(images, K, E)
        perm = [2, 0, 1]
        permuted = model(images[:, perm], K[:, perm], E[:, perm])
        alone = model(images[1:], K[1:], E[1:])
    assert torch.allclose(out, permuted, atol=1e-5)
    assert torch.allclose(out[1:], alone, atol=1e-5)


def test_calibration_conversions_round_trip():
    gen = torch.Generator().manual_seed(0)
    yaw = torch.rand(2, 3, generator=gen)
    R = rotation_z(yaw.double()) @ torch.from_numpy(OPENCV_TO_EGO)
    t = torch.randn(2, 3, 3, generator=gen, dtype=torch.float64)
    K = torch.tensor([[1266.0, 0, 816], [0, 1266.0, 491], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3, 3)
    post = torch.eye(3, dtype=torch.float64).expand(2, 3, 3, 3).clone()
    post[..., :2, :2] *= 0.22
    shift = torch.tensor([-5.0, -40.0, 0.0], dtype=torch.float64).expand(2, 3, 3)
    K2, E2 = from_lss_calibration(R, t, K, post, shift)
    pixel = torch.tensor([700.0, 400.0, 1.0], dtype=torch.float64)
    augmented = post[0, 0] @ pixel + shift[0, 0]
    assert torch.allclose(K2[0, 0] @ (torch.linalg.inv(K[0, 0]) @ pixel), augmented)  # same ray, augmented pixel
    back = to_lss_calibration(K2, E2)
    assert torch.allclose(back["rots"], R) and torch.allclose(back["trans"], t) and torch.equal(back["post_rots"][0, 0], torch.eye(3, dtype=torch.float64))
    Kc, ego_to_cam = to_cvt_calibration(K2, E2)
    assert torch.allclose(ego_to_cam @ E2, torch.eye(4, dtype=torch.float64).expand(2, 3, 4, 4), atol=1e-12)
    assert torch.allclose(from_cvt_calibration(Kc, ego_to_cam)[1], E2, atol=1e-12)


# -- the conformance kit -------------------------------------------------------------------------------

REFERENCE_LSS = functools.partial(LSSModel, variant="reference")
REFERENCE_CVT = functools.partial(CVTModel, variant="reference")


@parametrize_with_checks(
    [REFERENCE_LSS, REFERENCE_CVT],
    expected_failed_checks=lambda p: {
        "check_gradient_flow": "torchvision's zero_init_residual, as the official BEV encoder: each residual "
        "branch's last batch norm starts at 0, so the branch gets its first gradient after one step "
        "(test_zero_initialised_residual_branches_learn_after_one_step)"
    } if p is REFERENCE_LSS else {},
)
def test_vrkit_conformance(plugin, check):
    check(plugin)


def test_zero_initialised_residual_branches_learn_after_one_step():
    grid = BEVGrid(x=(-16.0, 16.0), y=(-16.0, 16.0), resolution=1.0)
    torch.manual_seed(0)
    model = LSSModel(grid=grid, variant="reference")
    images, K, E = bev_inputs(2, 1, 64, 96, seed=0)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(2):
        opt.zero_grad()
        model(images, K, E).pow(2).mean().backward()
        opt.step()
    silent = [n for n, p in model.named_parameters() if n.startswith("bevencode.layer") and (p.grad is None or not p.grad.abs().sum() > 0)]
    assert not silent


# -- recipes: presets, evaluate-then-fine-tune ---------------------------------------------------------

RECIPE = """
name: official
seed: 1
data: {adapter: boring, options: {num_frames: 4}, test_split: val}
rigs:
  source: {preset: nuscenes_front, resize: [64, 32]}
  sweeps: [{pitch: [-4]}]
grid: {x: [0, 16], y: [-8, 8], resolution: 1.0}
model: {name: lss, options: {variant: reference}}
synthesizers: {boring: {name: boring}}
experiments:
  - {kind: source, train: {max_steps: 0}}
  - {kind: nvs, synthesizer: boring, fractions: [0.5]}
train: {max_steps: 2, batch_size: 2}
trainer: {enable_progress_bar: false, accelerator: cpu}
outputs: {examples: 0, plots: false, html: false}
"""


def _registry():
    from test_runner import make_registry

    reg = make_registry()
    reg.register("bev_models", "lss", LSSModel)
    reg.register("bev_models", "cvt", CVTModel)
    return reg


@pytest.fixture
def official_recipe(tmp_path):
    torch.manual_seed(5)
    model = LSSModel(grid=BEVGrid(x=(0.0, 16.0), y=(-8.0, 8.0), resolution=1.0), variant="reference")
    torch.save(model.state_dict(), tmp_path / "model525000.pt")  # the official format: a plain state dict
    path = tmp_path / "official.yaml"
    path.write_text(RECIPE)
    return path, tmp_path / "model525000.pt"


def test_the_reference_variant_brings_its_published_optimisation(official_recipe):
    from vrkit.recipes import load_recipe

    path, ckpt = official_recipe
    given = f"model.checkpoint={ckpt}"
    recipe = load_recipe(path, [given], registry=_registry())
    t = recipe.train
    assert (t.optimizer, t.lr, t.weight_decay, t.gradient_clip_val, t.pos_weight, t.loss, t.schedule) == ("adam", 1e-3, 1e-7, 5.0, 2.13, "bce", "constant")
    assert load_recipe(path, [given, "train.lr=2e-4"], registry=_registry()).train.lr == 2e-4  # what the recipe says wins
    cvt = load_recipe(path, [given, "model.name=cvt"], registry=_registry())
    assert (cvt.train.optimizer, cvt.train.lr, cvt.train.schedule, cvt.train.loss, cvt.min_visibility) == ("adamw", 4e-3, "onecycle", "focal", 0.4)
    compact = load_recipe(path, [given, "model.options={}"], registry=_registry())
    assert (compact.train.optimizer, compact.train.gradient_clip_val) == ("adamw", None)
    with pytest.raises(ConfigError, match=r"model 'lss' needs width and height divisible by 32, got 48x32"):
        load_recipe(path, [given, "train.image_size=[48, 32]"], registry=_registry())


def test_an_official_checkpoint_is_evaluated_then_fine_tuned_in_one_recipe(official_recipe, tmp_path):
    from vrkit.recipes import build_plan, load_recipe
    from vrkit.runner import execute
    from vrkit.runner.stages import MODEL_FILE

    path, ckpt = official_recipe
    evaluate = load_recipe(path, [f"model.checkpoint={ckpt}", "train.max_steps=0"], registry=_registry())
    assert evaluate.skipped == ("nvs_boring",)
    execute(build_plan(evaluate), evaluate, tmp_path / "eval", quiet=True)
    report = (tmp_path / "eval" / "report.md").read_text()
    import hashlib

    assert f"Model: `lss`, variant `reference`; from checkpoint `model525000.pt` (SHA-256 {hashlib.sha256(ckpt.read_bytes()).hexdigest()[:16]}" in report
    tune = load_recipe(path, [f"model.checkpoint={ckpt}"], registry=_registry())
    plan = build_plan(tune)
    execute(plan, tune, tmp_path / "tune", quiet=True)
    from vrkit.runner import stage_folders

    folders = stage_folders(plan, tmp_path / "tune")
    tuned = [s for s in plan.stages if s.kind == "train" and s.id != "train/source"]
    assert tuned
    weights = torch.load(folders[tuned[0].id] / MODEL_FILE, weights_only=True)["state_dict"]
    start = torch.load(ckpt, weights_only=True)
    assert not torch.equal(weights["bevencode.up2.4.weight"], start["bevencode.up2.4.weight"])  # it trained from the checkpoint
    assert torch.equal(weights["dx"], start["dx"])


def test_cvt_trunk_recomputes_activations_when_they_would_be_large():
    trunk = CVTModel(grid=GRID, variant="reference").encoder.backbone.train()
    big, small = torch.empty(24, 3, 224, 480), torch.empty(1, 3, 224, 480)  # 5 GB of activations, 0.2 GB
    assert trunk.recomputes(big) and not trunk.recomputes(small)
    assert not trunk.eval().recomputes(big)
    always = CVTModel(grid=GRID, variant="reference", checkpointing=True).encoder.backbone.train()
    never = CVTModel(grid=GRID, variant="reference", checkpointing=False).encoder.backbone.train()
    assert always.recomputes(small) and not never.recomputes(big)
    with pytest.raises(ConfigError, match="checkpointing must be true, false or 'auto'"):
        CVTModel(grid=GRID, variant="reference", checkpointing="sometimes")


def test_recomputing_the_cvt_trunk_gives_the_same_gradients():
    grid = BEVGrid(x=(-16.0, 16.0), y=(-16.0, 16.0), resolution=1.0)
    images, K, E = bev_inputs(1, 2, 64, 96, seed=3)
    grads = []
    for checkpointing in (True, False):
        torch.manual_seed(0)
        model = CVTModel(grid=grid, variant="reference", checkpointing=checkpointing).train()
        torch.manual_seed(1)  # the same drop-connect draws
        model(images, K, E).square().mean().backward()
        grads.append({n: p.grad for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    assert all(torch.allclose(grads[0][n], grads[1][n], rtol=1e-4, atol=1e-7) for n in grads[0])


def test_a_pretrained_file_is_relative_to_the_recipe_and_keyed_by_its_bytes(official_recipe, tmp_path):
    from vrkit.recipes import build_plan, load_recipe

    path, ckpt = official_recipe
    (tmp_path / "weights").mkdir()
    (tmp_path / "weights" / "b0.pth").write_bytes(b"first")
    path.write_text(path.read_text().replace("options: {variant: reference}", "options: {variant: reference, pretrained: weights/b0.pth}"))
    recipe = load_recipe(path, [f"model.checkpoint={ckpt}"], registry=_registry())
    assert recipe.model.options["pretrained"] == str((tmp_path / "weights" / "b0.pth").resolve())
    before = build_plan(recipe)["train/source"].key
    (tmp_path / "weights" / "b0.pth").write_bytes(b"second")
    after = build_plan(load_recipe(path, [f"model.checkpoint={ckpt}"], registry=_registry()))["train/source"].key
    assert before != after
    (tmp_path / "weights" / "b0.pth").unlink()
    with pytest.raises(ConfigError, match=r"model\.options\.pretrained: cannot read"):
        load_recipe(path, [f"model.checkpoint={ckpt}"], registry=_registry())
