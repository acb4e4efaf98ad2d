"""vrkit.testing both ways: the boring plugins pass every check, broken ones fail for the right reason."""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import pytest
import torch

from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError, ShapeError
from vrkit.interfaces import DatasetAdapter
from vrkit.testing import (
    BoringBEVModel,
    BoringDataset,
    BoringSynthesizer,
    Check,
    ConformanceError,
    bev_inputs,
    boring_frame,
    boring_rig,
    check_bev_model,
    check_dataset_adapter,
    check_plugin,
    check_view_synthesizer,
    checks_for,
    parametrize_with_checks,
)
from vrkit.testing import bev as bev_checks
from vrkit.testing import dataset as dataset_checks
from vrkit.testing import synthesizer as synth_checks


# Tiny tensors: one torch thread per module (see conftest.py).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


# -- the boring plugins pass everything, through the public third-party recipe ----------------------


@parametrize_with_checks([BoringBEVModel, BoringSynthesizer, BoringDataset])
def test_boring_plugins_conform(plugin, check):
    check(plugin)


def test_parametrize_ids_are_readable():
    mark = parametrize_with_checks([BoringBEVModel])
    assert mark.args[0] == "plugin, check"
    ids = [p.id for p in mark.args[1]]
    assert ids[:2] == ["BoringBEVModel-check_builds", "BoringBEVModel-check_output_shape"]
    assert "BoringBEVModel-check_gradient_flow" in ids
    assert len(ids) == len(checks_for(BoringBEVModel)) + 1 == len(set(ids))


def test_expected_failed_checks_become_strict_xfails():
    mark = parametrize_with_checks([HardCodedDtype], expected_failed_checks={"check_follows_dtype": "float32 only"})
    marked = {p.id: p.marks for p in mark.args[1] if p.marks}
    assert list(marked) == ["HardCodedDtype-check_follows_dtype"]
    (xfail,) = marked["HardCodedDtype-check_follows_dtype"]
    assert xfail.kwargs == {"reason": "float32 only", "strict": True, "raises": ConformanceError}
    with pytest.raises(ConfigError, match=r"names unknown checks \['check_nothing'\]"):
        parametrize_with_checks([BoringBEVModel], expected_failed_checks=lambda p: {"check_nothing": "?"})


def test_checks_for_kinds_classes_and_partials():
    names = [c.name for c in checks_for("bev_models")]
    assert names[:3] == ["check_output_shape", "check_output_dtype", "check_image_sizes"]
    assert {"check_uses_extrinsics", "check_refuses_bad_input", "check_state_dict_round_trip"} <= set(names)
    assert checks_for(functools.partial(BoringBEVModel, channels=4)) == checks_for("bev_models")
    assert [c.name for c in checks_for(BoringSynthesizer)][0] == "check_fit"
    assert all(isinstance(c, Check) and c.kind == "datasets" for c in checks_for(BoringDataset))
    with pytest.raises(ConfigError, match="int should subclass one of vrkit.interfaces' BEVModel, ViewSynthesizer, DatasetAdapter or Exporter"):
        checks_for(int)
    with pytest.raises(ConfigError, match="unknown plugin kind 'models'"):
        checks_for("models")


def test_whole_suites_and_factories_pass():
    check_bev_model(BoringBEVModel, grid=BEVGrid(x=(0.0, 16.0), y=(-8.0, 8.0), resolution=1.0))
    check_bev_model(functools.partial(BoringBEVModel, channels=4, depths=(3.0, 6.0)))
    check_view_synthesizer(BoringSynthesizer)
    check_dataset_adapter(functools.partial(BoringDataset, num_frames=2, preset="nuscenes_6cam", cameras=2))


def test_check_plugin_loads_from_a_registry():
    from vrkit.registry import Registry

    reg = Registry([])
    reg.register("bev_models", "boring", BoringBEVModel)
    reg.register("bev_models", "shape", WrongShape)
    check_plugin("bev_models", "boring", registry=reg)
    with pytest.raises(ConformanceError, match=r"BEV model WrongShape should return logits \[B, C, X, Y\]"):
        check_plugin("bev_models", "shape", registry=reg)


def test_check_functions_need_no_pytest():
    """Only parametrize_with_checks imports pytest, inside the function: no module imports it at load time."""
    import ast
    from pathlib import Path

    import vrkit.testing

    for path in Path(vrkit.testing.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        top_level = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
        names = {a.name.split(".")[0] for n in top_level for a in n.names} | {
            (n.module or "").split(".")[0] for n in top_level if isinstance(n, ast.ImportFrom)
        }
        assert "pytest" not in names, path.name


# -- known answers for the boring plugins ---------------------------------------------------------


def test_boring_model_moves_with_the_cameras():
    """Moving every camera 2 m left shifts the BEV output exactly two 1 m cells left (away from the borders)."""
    grid = BEVGrid(x=(-16.0, 16.0), y=(-16.0, 16.0), resolution=1.0)
    torch.manual_seed(0)
    model = BoringBEVModel(grid, channels=4).double().eval()
    images, K, E = bev_inputs(1, 2, 32, 64, dtype=torch.float64)
    moved = E.clone()
    moved[..., 1, 3] += 2.0
    with torch.no_grad():
        out, out_moved = model(images, K, E), model(images, K, moved)
    Y = grid.shape[2]
    # The 3x3 head sees one cell either side, so columns 3 .. Y-2 are unaffected by the borders.
    torch.testing.assert_close(out_moved[..., 3 : Y - 1], out[..., 1 : Y - 3], atol=1e-9, rtol=0)
    assert not torch.allclose(out_moved, out)


def test_boring_model_lifts_into_the_predicted_cells():
    """With constant features, exactly the cells the calibration predicts for the lifted pixels are non-empty."""
    grid = BEVGrid(x=(-16.0, 16.0), y=(-16.0, 16.0), resolution=1.0)
    model = BoringBEVModel(grid, channels=2, depths=(5.0,)).double().eval()
    images, K, E = bev_inputs(1, 1, 8, 16, dtype=torch.float64)
    pooled = {}
    model.head.register_forward_hook(lambda m, args, out: pooled.setdefault("bev", args[0]))
    with torch.no_grad():
        model(images, K, E)
    occupied = (pooled["bev"][0].abs().sum(0) > 0).nonzero().tolist()
    # Stride-4 cell centres u = 1.5, 5.5, 9.5, 13.5 (v is irrelevant on the ground plane's x, y).
    f, cx = K[0, 0, 0, 0].item(), K[0, 0, 0, 2].item()
    expected = set()
    for u in (1.5, 5.5, 9.5, 13.5):
        lateral = -(u - cx) / f * 5.0  # camera x (right) is ego -y; depth 5 m is ego x
        x, y = 1.0 + 5.0, lateral
        expected.add((math.floor(x + 16.0), math.floor(y + 16.0)))
    assert {tuple(c) for c in occupied} == expected


def test_boring_synthesizer_is_exact_for_rotations():
    """A bright spot seen by the source camera appears where the yawed target camera sees the same ray."""
    rig = boring_rig(width=128, height=64)
    cam = rig.cameras[0]
    target = rig.perturb(yaw=math.radians(4.0))
    point = torch.tensor([[20.0, 1.0, 1.0]], dtype=torch.float64)  # ego, 20 m ahead, 1 m left
    (uv_s,), _, _ = cam.project_ego(point)
    (uv_t,), _, _ = target.cameras[0].project_ego(point)
    v, u = torch.meshgrid(torch.arange(64.0), torch.arange(128.0), indexing="ij")
    spot = torch.exp(-((u - uv_s[0]) ** 2 + (v - uv_s[1]) ** 2) / (2 * 1.5**2)).float()
    frame = boring_frame(rig=rig).replace(images=spot.expand(1, 3, 64, 128).clone())
    out = BoringSynthesizer().synthesize(frame, target)
    peak = out.images[0, 0].argmax()
    found = (int(peak % 128), int(peak // 128))
    assert abs(found[0] - float(uv_t[0])) <= 1.0 and abs(found[1] - float(uv_t[1])) <= 1.0
    assert abs(float(uv_t[0]) - float(uv_s[0])) > 5  # the spot really moved
    # Yawing left moves content right, so the left edge has no source pixels.
    assert not out.valid[0, 0, :, 0].any() and out.valid[0, 0, :, -1].all()


def test_boring_dataset_is_a_sequence():
    data = BoringDataset(num_frames=3)
    frames = data.frames("val")
    assert len(frames) == 3 and [f.neighbours for f in frames] == [{1: 1}, {-1: 0, 1: 2}, {-1: 1}]
    assert frames[-1].token == "boring-val-002" and frames[0].image_size == (64, 32)
    assert torch.equal(frames[1].boxes.instance, torch.arange(3))
    # Cars drive 0.5 m forward per frame.
    torch.testing.assert_close(frames[1].boxes.center[:, 0] - frames[0].boxes.center[:, 0], torch.full((3,), 0.5, dtype=torch.float64))
    assert not torch.equal(frames[0].images, data.frames("train")[0].images)
    with pytest.raises(IndexError):
        frames[3]


# -- broken BEV models fail for the right reason ----------------------------------------------------


class WrongShape(BoringBEVModel):
    def forward(self, images, intrinsics, extrinsics):
        return super().forward(images, intrinsics, extrinsics)[:, :1]


class IgnoresExtrinsics(BoringBEVModel):
    def forward(self, images, intrinsics, extrinsics):
        fixed = torch.zeros_like(extrinsics)
        fixed[..., :3, :3] = torch.as_tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=extrinsics.dtype)
        fixed[..., 3, 3] = 1.0
        return super().forward(images, intrinsics, fixed)


class OnlyTranslation(BoringBEVModel):
    """Reads where the cameras are, not where they look."""

    def forward(self, images, intrinsics, extrinsics):
        fixed = extrinsics.clone()
        fixed[..., :3, :3] = torch.as_tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=extrinsics.dtype)
        return super().forward(images, intrinsics, fixed)


class OnlyRotation(BoringBEVModel):
    """Reads where the cameras look, not where they are."""

    def forward(self, images, intrinsics, extrinsics):
        fixed = extrinsics.clone()
        fixed[..., :3, 3] = 0.0
        return super().forward(images, intrinsics, fixed)


class Transposed(BoringBEVModel):
    """Returns [B, C, Y, X]: on a square grid it would pass."""

    def forward(self, images, intrinsics, extrinsics):
        return super().forward(images, intrinsics, extrinsics).transpose(-1, -2).contiguous()


class IgnoresIntrinsics(BoringBEVModel):
    def forward(self, images, intrinsics, extrinsics):
        H, W = images.shape[-2:]
        fixed = torch.tensor([[W, 0.0, W / 2], [0.0, W, H / 2], [0.0, 0.0, 1.0]], dtype=images.dtype)
        return super().forward(images, fixed.expand_as(intrinsics), extrinsics)


class FirstCameraOnly(BoringBEVModel):
    """Reads camera 0 alone: every check that changes all cameras at once passes."""

    def forward(self, images, intrinsics, extrinsics):
        n = images.shape[1]
        return super().forward(images[:, :1].expand_as(images), intrinsics[:, :1].expand(-1, n, -1, -1),
                               extrinsics[:, :1].expand(-1, n, -1, -1))


class NoisyForward(BoringBEVModel):
    def forward(self, images, intrinsics, extrinsics):
        out = super().forward(images, intrinsics, extrinsics)
        return out + 0.01 * torch.randn_like(out)


class DetachedEncoder(BoringBEVModel):
    """The encoder's output is detached, so the encoder never learns."""

    def __init__(self, grid, channels=8):
        super().__init__(grid, channels=channels)
        self.encoder.register_forward_hook(lambda m, args, out: out.detach())


class DetachedEncoderDeclared(DetachedEncoder):
    unused_parameters = ("encoder.*",)


class ForgetsWeights(BoringBEVModel):
    """A random output bias kept in a non-persistent buffer: registered, but not saved."""

    def __init__(self, grid, channels=8):
        super().__init__(grid, channels=channels)
        self.register_buffer("bias", torch.randn(grid.shape[0], 1, 1), persistent=False)

    def forward(self, images, intrinsics, extrinsics):
        return super().forward(images, intrinsics, extrinsics) + self.bias


class PlainTensorAttribute(BoringBEVModel):
    def __init__(self, grid, channels=8):
        super().__init__(grid, channels=channels)
        self.scale = torch.ones(1)

    def forward(self, images, intrinsics, extrinsics):
        return super().forward(images, intrinsics, extrinsics) * self.scale.to(images.device)


class HardCodedDtype(BoringBEVModel):
    def forward(self, images, intrinsics, extrinsics):
        return super().forward(images.float(), intrinsics.float(), extrinsics.float())


class SparseProduct(BoringBEVModel):
    """Ends with a CSR matrix product, which has no bfloat16 kernel on the CPU (LSS's pooling had this bug)."""

    def forward(self, images, intrinsics, extrinsics):
        out = super().forward(images, intrinsics, extrinsics)
        flat = out.flatten(1).T  # [C*X*Y, B]
        n = flat.shape[0]
        with warnings.catch_warnings():  # torch's "beta" notice
            warnings.simplefilter("ignore")
            eye = torch.sparse_csr_tensor(torch.arange(n + 1), torch.arange(n), torch.ones(n, dtype=flat.dtype), (n, n), check_invariants=False)
        return (eye @ flat).T.reshape(out.shape)


class LargeCancellation(BoringBEVModel):
    """Adds and subtracts two equal matrix products of size 1e4: exact in float32, 20-odd off in bfloat16."""

    def forward(self, images, intrinsics, extrinsics):
        out = super().forward(images, intrinsics, extrinsics)
        big = torch.full((1, 1, 1, out.shape[-1]), 1.0e4 / 3, device=out.device, dtype=out.dtype)
        ones = torch.ones(out.shape[-1], out.shape[-1], device=out.device, dtype=out.dtype) / out.shape[-1]
        return out + (out @ ones + big @ ones) - big @ ones - out @ ones


class NoInputChecks(BoringBEVModel):
    """Drops the base class's input check and converts whatever it gets."""

    def __init__(self, grid, channels=8):
        super().__init__(grid, channels=channels)
        self._forward_pre_hooks.clear()

    def forward(self, images, intrinsics, extrinsics):
        if images.ndim == 4:
            images, intrinsics, extrinsics = images[None], intrinsics[:1], extrinsics[:1]
        return super().forward(images.float(), intrinsics, extrinsics)


class NoBatchDim(NoInputChecks):
    def forward(self, images, intrinsics, extrinsics):
        return BoringBEVModel.forward(self, images, intrinsics, extrinsics)


class SeedlessInit(BoringBEVModel):
    def __init__(self, grid, channels=8):
        super().__init__(grid, channels=channels)
        with torch.no_grad():
            self.head[-1].bias.copy_(torch.from_numpy(np.random.default_rng().normal(size=grid.shape[0])))


@pytest.mark.parametrize(
    "broken, check, message",
    [
        (WrongShape, "check_output_shape", "BEV model WrongShape should return logits [B, C, X, Y] = [2, 2, 32, 24] for 1 camera(s); found logits of shape [2, 1, 32, 24]"),
        (IgnoresExtrinsics, "check_uses_extrinsics", "BEV model IgnoresExtrinsics should use the rotation of the extrinsics (cameras turned 30 deg in place change the logits); found identical logits"),
        (OnlyTranslation, "check_uses_extrinsics", "BEV model OnlyTranslation should use the rotation of the extrinsics (cameras turned 30 deg in place change the logits); found identical logits"),
        (OnlyRotation, "check_uses_extrinsics", "BEV model OnlyRotation should use the translation of the extrinsics (cameras moved 2 m sideways, not turned, change the logits); found identical logits"),
        (Transposed, "check_output_shape", "BEV model Transposed should return logits [B, C, X, Y] = [2, 2, 32, 24] for 1 camera(s); found logits of shape [2, 2, 24, 32]"),
        (IgnoresIntrinsics, "check_uses_intrinsics", "BEV model IgnoresIntrinsics should use the intrinsics (focal lengths x1.5 change the logits); found identical logits"),
        (FirstCameraOnly, "check_uses_every_camera", "BEV model FirstCameraOnly should use every camera's image (changing camera 1's alone changes the logits); found identical logits"),
        (NoisyForward, "check_deterministic", "BEV model NoisyForward should return the same logits for the same input and seed (in eval mode); found a largest difference of"),
        (SeedlessInit, "check_deterministic", "BEV model SeedlessInit should initialise identically under the same torch.manual_seed; found different head.2.bias"),
        (DetachedEncoder, "check_gradient_flow", "BEV model DetachedEncoder should give a non-zero gradient to every trainable parameter (declare legitimately unused ones in unused_parameters); found 4 of 8 trainable parameter tensors (50%) without gradient: encoder.0.weight, encoder.0.bias, encoder.2.weight, encoder.2.bias"),
        (ForgetsWeights, "check_state_dict_round_trip", "BEV model ForgetsWeights should give identical logits after load_state_dict into a new instance; found a largest difference of"),
        (PlainTensorAttribute, "check_device", "BEV model PlainTensorAttribute should register every tensor it keeps as a parameter or buffer (so it follows .to(device)); found plain tensor attribute(s) PlainTensorAttribute.scale"),
        (HardCodedDtype, "check_follows_dtype", "BEV model HardCodedDtype should run on float64 inputs after model.double(); found RuntimeError"),
        (SparseProduct, "check_mixed_precision", "BEV model SparseProduct should run under bfloat16 autocast (trainer.precision bf16-mixed); found NotImplementedError"),
        (LargeCancellation, "check_mixed_precision", "BEV model LargeCancellation should give logits under bfloat16 autocast within 0.05 of float32's (relative to 1 + max |logit|); found"),
        (NoInputChecks, "check_refuses_bad_input", "BEV model NoInputChecks should refuse images without the batch dimension with vrkit.errors.ShapeError; found it returned shape [1, 2, 32, 24]"),
        (NoBatchDim, "check_refuses_bad_input", "BEV model NoBatchDim should refuse images without the batch dimension with vrkit.errors.ShapeError; found ValueError"),
    ],
    ids=lambda v: v.__name__ if isinstance(v, type) else None,
)
def test_broken_bev_models_fail_for_the_right_reason(broken, check, message):
    with pytest.raises(ConformanceError) as info:
        getattr(bev_checks, check)(broken)
    assert str(info.value).startswith(message)


def test_only_the_per_camera_check_sees_a_first_camera_only_model():
    failed = []
    for check in bev_checks.BEV_CHECKS:
        try:
            check.func(FirstCameraOnly)
        except ConformanceError:
            failed.append(check.name)
    assert failed == ["check_uses_every_camera"]


def test_declared_unused_parameters_are_exempt():
    bev_checks.check_gradient_flow(DetachedEncoderDeclared)


def test_a_model_that_declares_float32_is_not_checked_under_autocast():
    class SparseProductDeclared(SparseProduct):
        mixed_precision = False  # precision: auto trains it in 32-true (tests/test_precision.py)

    bev_checks.check_mixed_precision(SparseProductDeclared)


def test_stride_violation_must_be_refused():
    class AcceptsAnySize(NoInputChecks):
        def forward(self, images, intrinsics, extrinsics):
            if images.ndim != 5 or images.dtype != torch.float32 or intrinsics.shape[1] != images.shape[1] or extrinsics.shape[-2] != 4:
                raise ShapeError("bad input")
            return BoringBEVModel.forward(self, images, intrinsics, extrinsics)

    with pytest.raises(ConformanceError, match=r"should refuse 65x33 images \(stride 4\) with vrkit.errors.ShapeError; found it returned shape"):
        bev_checks.check_refuses_bad_input(AcceptsAnySize)


# -- broken synthesizers --------------------------------------------------------------------------


class MovesBoxes(BoringSynthesizer):
    def synthesize_frame(self, frame, target):
        out = super().synthesize_frame(frame, target)
        shift = np.eye(4)
        shift[0, 3] = 1.0
        return out.replace(boxes=out.boxes.transform(shift))


class Mirrors(BoringSynthesizer):
    def synthesize_frame(self, frame, target):
        out = super().synthesize_frame(frame, target)
        return out.replace(images=out.images.flip(-1))


class KeepsSourceSize(BoringSynthesizer):
    def synthesize_frame(self, frame, target):
        return frame.replace(rig=target, valid=torch.ones_like(frame.images[:, :1], dtype=torch.bool))


class SkipsNameCheck(BoringSynthesizer):
    def synthesize(self, frame, target):
        return self.synthesize_frame(frame, target)


class NoisySynth(BoringSynthesizer):
    def synthesize_frame(self, frame, target):
        out = super().synthesize_frame(frame, target)
        return out.replace(images=(out.images + 0.01 * torch.rand_like(out.images)).clamp(0, 1))


class ForgetsFit(BoringSynthesizer):
    """Learns a gain in fit() but does not save it."""

    requires_fit = True

    def __init__(self):
        self.gain = 0.5

    def fit(self, frames, *, trainer=None):
        self.gain = 1.0

    def synthesize_frame(self, frame, target):
        out = super().synthesize_frame(frame, target)
        return out.replace(images=out.images * self.gain)


class FitCrashes(BoringSynthesizer):
    requires_fit = True


class IgnoresTargetPose(BoringSynthesizer):
    """Resizes the source image to the target's size and returns it: right shapes, wrong view."""

    def synthesize_frame(self, frame, target):
        size = (target.cameras[0].height, target.cameras[0].width)
        images = torch.nn.functional.interpolate(frame.images, size=size, mode="bilinear", align_corners=False)
        return frame.replace(rig=target, images=images, valid=torch.ones_like(images[:, :1], dtype=torch.bool))


@pytest.mark.parametrize(
    "broken, check, message",
    [
        (MovesBoxes, "check_boxes_unchanged", "View synthesizer MovesBoxes should pass the frame's boxes through unchanged (they are in the ego frame); found 3 boxes that differ"),
        (Mirrors, "check_identity", "View synthesizer Mirrors should return the input for an identity rig change (mean error <= 0.02); found a mean absolute error of"),
        (KeepsSourceSize, "check_output_rig_and_shapes", "View synthesizer KeepsSourceSize should synthesize into a turned rig resized to 96x48; found ShapeError"),
        (SkipsNameCheck, "check_refuses_mismatched_cameras", "View synthesizer SkipsNameCheck should refuse a target rig with other camera names with vrkit.errors.ConfigError; found no error"),
        (NoisySynth, "check_deterministic", "View synthesizer NoisySynth should return the same frame for the same input and seed; found a largest image difference of"),
        (ForgetsFit, "check_state_dict_round_trip", "View synthesizer ForgetsFit should give the same output after load_state_dict into a new (unfitted) instance"),
        (IgnoresTargetPose, "check_follows_rotation", "View synthesizer IgnoresTargetPose should move image content by the rotation homography for a pure rotation"),
        (FitCrashes, "check_fit", "View synthesizer FitCrashes should fit on 3 boring frames with a 2-step trainer; found NotImplementedError"),
    ],
    ids=lambda v: v.__name__ if isinstance(v, type) else None,
)
def test_broken_synthesizers_fail_for_the_right_reason(broken, check, message):
    with pytest.raises(ConformanceError) as info:
        getattr(synth_checks, check)(broken)
    assert str(info.value).startswith(message)


# -- broken dataset adapters ----------------------------------------------------------------------


class RigMismatch(BoringDataset):
    def frame(self, split, index, rig):
        return super().frame(split, index, rig.resized(32, 16))


class ServesAnyRig(BoringDataset):
    def frames(self, split, rig=None):
        self.check_split(split)
        return super().frames(split, None)


class AnySplit(BoringDataset):
    def frames(self, split, rig=None):
        return super().frames("train", rig)


class Bytes(BoringDataset):
    def frame(self, split, index, rig):
        f = super().frame(split, index, rig)
        return f.replace(images=f.images * 255)


class BadNeighbours(BoringDataset):
    def frame(self, split, index, rig):
        return super().frame(split, index, rig).replace(neighbours={1: index + 10})


class Flaky(BoringDataset):
    def frame(self, split, index, rig):
        f = super().frame(split, index, rig)
        return f.replace(images=torch.rand_like(f.images))


class ListSplits(BoringDataset):
    def splits(self):
        return ["train", "val"]


class Empty(BoringDataset):
    @classmethod
    def example_options(cls):
        return {"num_frames": 0}


class EagerFrames(BoringDataset):
    """Reads every frame when frames() is called."""

    def frames(self, split, rig=None):
        self.check_split(split)
        rig = self.check_rig(rig)
        return [self.frame(split, i, rig) for i in range(self.num_frames)]


class FullSizeIntrinsics(BoringDataset):
    """64x32 images described with the full-size (1600x900) camera's intrinsics."""

    def frame(self, split, index, rig):
        import dataclasses

        from vrkit.rig import RigSpec
        from vrkit.rig import preset as load_preset

        f = super().frame(split, index, rig)
        full = load_preset("nuscenes_front").cameras[0].model
        cams = tuple(dataclasses.replace(c, model=full) for c in f.rig.cameras)
        return f.replace(rig=RigSpec(f.rig.name, cams, f.rig.deltas))


class ClaimsRendering(BoringDataset):
    """Says it renders any rig but returns source-rig frames."""

    renders_any_rig = True

    def frames(self, split, rig=None):
        return super().frames(split, None)


@pytest.mark.parametrize(
    "broken, check, message",
    [
        (RigMismatch, "check_source_rig", "Dataset adapter RigMismatch should return frames of its source rig 'nuscenes_front' when rig=None; found rig 'nuscenes_front' (same name, other cameras) in frame 0 of 'train'"),
        (ServesAnyRig, "check_foreign_rig", "Dataset adapter ServesAnyRig should refuse a foreign rig with vrkit.errors.UnsupportedRigError (it does not set renders_any_rig); found no error"),
        (ClaimsRendering, "check_foreign_rig", "Dataset adapter ClaimsRendering should render frames of the requested rig 'nuscenes_front@pitch+3_height+0.10' (renders_any_rig); found rig 'nuscenes_front'"),
        (AnySplit, "check_unknown_split", "Dataset adapter AnySplit should refuse an unknown split with vrkit.errors.ConfigError; found no error"),
        (Bytes, "check_frames_valid", "Dataset adapter Bytes should return float images in [0, 1]; found torch.float32 values in"),
        (BadNeighbours, "check_neighbours", "Dataset adapter BadNeighbours should give neighbours as {int offset: index in [0, 3)}; found 1: 10 in frame 0 of 'train'"),
        (Flaky, "check_deterministic_reads", "Dataset adapter Flaky should return equal frames when the same index is read twice"),
        (ListSplits, "check_splits", "Dataset adapter ListSplits should return a non-empty tuple of split names (str) from splits(); found ['train', 'val']"),
        (EagerFrames, "check_lazy_frames", "Dataset adapter EagerFrames should return frames lazily (frames() reads nothing; a frame is read when indexed, e.g. with vrkit.LazyFrames); found frames() called frame() 3 times"),
        (FullSizeIntrinsics, "check_intrinsics_fit_images", "Dataset adapter FullSizeIntrinsics should give intrinsics of the 64x32 images it returns (principal point inside the image; scale them with the images); found camera CAM_FRONT with principal point"),
        (Empty, "check_splits", "Dataset adapter Empty should return at least one frame for split 'train'; found an empty sequence"),
    ],
    ids=lambda v: v.__name__ if isinstance(v, type) else None,
)
def test_broken_datasets_fail_for_the_right_reason(broken, check, message):
    with pytest.raises(ConformanceError) as info:
        getattr(dataset_checks, check)(broken)
    assert str(info.value).startswith(message)


def test_renderable_adapter_is_held_to_the_requested_rig():
    class Renders(DatasetAdapter):
        renders_any_rig = True

        def __init__(self):
            self.data = BoringDataset(num_frames=2)

        def splits(self):
            return self.data.splits()

        def source_rig(self):
            return self.data.source_rig()

        def frames(self, split, rig=None):
            self.check_split(split)
            rig = self.check_rig(rig)
            return [self.data.frame(split, i, rig) for i in range(2)]

    check_dataset_adapter(Renders)


@pytest.mark.parametrize(
    "broken, suite",
    [(WrongShape, check_bev_model), (IgnoresExtrinsics, check_bev_model), (MovesBoxes, check_view_synthesizer), (BadNeighbours, check_dataset_adapter)],
    ids=lambda v: v.__name__,
)
def test_whole_suite_stops_at_the_first_failure(broken, suite):
    with pytest.raises(ConformanceError, match=f"{broken.__name__} should"):
        suite(broken)


def test_example_options_may_name_the_grid():
    grid = BEVGrid(x=(0.0, 12.0), y=(-4.0, 4.0), resolution=1.0)

    class WithGrid(BoringBEVModel):
        @classmethod
        def example_options(cls):
            return {"channels": 4, "grid": grid}

    seen = []
    WithGrid.forward = lambda self, *a: seen.append(self.grid) or BoringBEVModel.forward(self, *a)
    bev_checks.check_output_shape(WithGrid)
    assert seen and all(g == grid for g in seen)
    three = BEVGrid(x=(0.0, 16.0), y=(-8.0, 8.0), resolution=1.0, classes={"a": ("a",), "b": ("b",), "c": ("c",)})
    with pytest.raises(ConformanceError, match=r"= \[2, 3, 16, 16\] for 1 camera\(s\); found logits of shape \[2, 1, 16, 16\]"):
        bev_checks.check_output_shape(WrongShape, grid=three)


@parametrize_with_checks([HardCodedDtype], expected_failed_checks={"check_follows_dtype": "float32 only (test of xfail)"})
def test_expected_failures_in_use(plugin, check):
    check(plugin)


@parametrize_with_checks([FirstCameraOnly], expected_failed_checks={"check_uses_every_camera": "single-camera by design"})
def test_a_single_camera_model_declares_the_per_camera_check(plugin, check):
    check(plugin)


# -- the kit's own failures: one readable test each -------------------------------------------------


class NotAPlugin:
    """Has the methods, lacks the interface."""

    def forward(self, images, intrinsics, extrinsics):
        return images


class RejectsExampleOptions(BoringBEVModel):
    @classmethod
    def example_options(cls):
        return {"channels": 8, "colour": "red"}


def test_a_class_outside_the_interfaces_is_one_failing_test_not_a_collection_error():
    params = parametrize_with_checks([NotAPlugin, BoringBEVModel]).args[1]
    assert [p.id for p in params if p.id.startswith("NotAPlugin")] == ["NotAPlugin-check_interface"]
    assert sum(p.id.startswith("BoringBEVModel") for p in params) == len(checks_for(BoringBEVModel)) + 1
    plugin, check = next(p.values for p in params if p.id == "NotAPlugin-check_interface")
    with pytest.raises(ConformanceError, match="NotAPlugin should subclass one of vrkit.interfaces' BEVModel, .*; found a subclass of object"):
        check(plugin)


def test_rejected_example_options_fail_once_and_skip_the_rest():
    params = {p.id: p.values for p in parametrize_with_checks([RejectsExampleOptions]).args[1]}
    plugin, builds = params["RejectsExampleOptions-check_builds"]
    with pytest.raises(ConformanceError, match=r"RejectsExampleOptions should build from its example options .*; found TypeError: .*colour"):
        builds(plugin)
    skipped = 0
    for name, (plugin, check) in params.items():
        if name.endswith("check_builds"):
            continue
        with pytest.raises(pytest.skip.Exception, match="see RejectsExampleOptions-check_builds"):
            check(plugin)
        skipped += 1
    assert skipped == len(checks_for(RejectsExampleOptions))


def test_check_entry_point_tests_the_name_a_recipe_uses():
    from vrkit.registry import Registry
    from vrkit.testing import check_entry_point

    reg = Registry([])
    reg.register("bev_models", "boring", BoringBEVModel)
    reg.register("synthesizers", "warp", BoringSynthesizer)
    assert check_entry_point("bev_models", "boring", BoringBEVModel, registry=reg) is BoringBEVModel
    with pytest.raises(ConformanceError, match="entry point 'bornig' in group 'vrkit.bev_models' should load a plugin; found"):
        check_entry_point("bev_models", "bornig", registry=reg)
    with pytest.raises(ConformanceError, match="should load vrkit.testing.boring.WrongShape|should load .*WrongShape"):
        check_entry_point("bev_models", "boring", WrongShape, registry=reg)
    with pytest.raises(ConformanceError, match="entry point 'warp' in group 'vrkit.bev_models' should load a plugin"):
        check_entry_point("bev_models", "warp", registry=reg)
