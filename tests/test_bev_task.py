"""BEVTask: per-rig IoU logging, the visibility filter, divergence, checkpoints and learning."""

import math

import lightning as L
import pytest
import torch

from vrkit.data import BEVGrid
from vrkit.errors import ConfigError
from vrkit.interfaces import BEVModel
from vrkit.training import BEVDataModule, BEVTask, NonFiniteLossError
from vrkit.training.toy import ToyBoxWorld, toy_rig
from vrkit_lss import LSSModel

GRID = BEVGrid(x=(0.0, 32.0), y=(-16.0, 16.0), resolution=1.0)


class ConstantModel(BEVModel):
    """Predicts the same logit everywhere (plus a parameter, so optimisers have something)."""

    def __init__(self, grid, value: float = 1.0):
        super().__init__(grid)
        self.value = value
        self.bias = torch.nn.Parameter(torch.zeros(()))

    def forward(self, images, intrinsics, extrinsics):
        return torch.full((images.shape[0], *self.grid.shape), self.value, dtype=images.dtype) + self.bias


def _trainer(**kw):
    defaults = dict(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    return L.Trainer(**{**defaults, **kw})


@pytest.fixture(scope="module")
def world():
    return ToyBoxWorld(num_frames=4, rig=toy_rig(width=64, height=32))


def test_one_iou_entry_per_rig_with_dataset_level_values(world):
    source = world.source_rig()
    target = source.perturb(yaw=math.radians(15.0))
    dm = BEVDataModule.from_adapter(world, GRID, eval_rigs={"source": source, "yaw15": target}, batch_size=3)
    results = _trainer().test(BEVTask(ConstantModel(GRID)), dm, verbose=False)
    assert [set(r) for r in results] == [{"test/iou/source"}, {"test/iou/yaw15"}]
    # Predicting "vehicle" everywhere: IoU = positive cells / all cells over the whole set.
    for r, loader in zip(results, dm.test_dataloader()):
        bev = torch.cat([b["bev"] for b in loader])
        assert r[next(iter(r))] == pytest.approx(float(bev.sum() / bev.numel()), rel=1e-5)


def test_visibility_filter_leaves_barely_visible_boxes_out(world):
    dm = BEVDataModule.from_adapter(world, GRID, batch_size=4)
    batches = list(dm.test_dataloader()[0])
    bev = torch.cat([b["bev"] for b in batches])
    vis = torch.cat([b["visibility"] for b in batches])
    threshold = float(vis[bev > 0].median())
    keep = (bev == 0) | (vis >= threshold)
    assert (~keep).any()
    task = BEVTask(ConstantModel(GRID), min_visibility=threshold)
    (r,) = _trainer().test(task, dm, verbose=False)
    expected = float((bev * keep).sum() / keep.sum())
    assert r[f"test/iou/{world.source_rig().name}"] == pytest.approx(expected, rel=1e-5)


class TurnsNaN(ConstantModel):
    """Finite on its first batch, NaN from then on: a training that diverges."""

    def forward(self, images, intrinsics, extrinsics):
        self.calls = getattr(self, "calls", 0) + 1
        out = super().forward(images, intrinsics, extrinsics)
        return out if self.calls == 1 else out * float("nan")


def test_non_finite_loss_stops_training_naming_the_step(world):
    dm = BEVDataModule.from_adapter(world, GRID, batch_size=2)
    task = BEVTask(TurnsNaN(GRID), schedule="constant")
    with pytest.raises(NonFiniteLossError, match=r"at step 1 .*batch 1"):
        _trainer(max_steps=3, limit_val_batches=0).fit(task, dm)


def test_a_model_whose_first_batch_is_not_finite_is_named():
    from vrkit.errors import PluginFailure
    from vrkit.training.task import check_logits

    model = ConstantModel(GRID, value=float("nan"))
    with pytest.raises(PluginFailure, match="BEV model ConstantModel returned NaN or infinite logits on its first batch"):
        check_logits(torch.full((2, *GRID.shape), float("nan")), model, 2)
    with pytest.raises(PluginFailure, match="^bev_models plugin 'const' from acme-vr returned NaN or infinite logits"):
        check_logits(torch.full((2, *GRID.shape), float("nan")), model, 2, "bev_models plugin 'const' from acme-vr")
    with pytest.raises(PluginFailure, match=r"returned logits of shape \[1, ") as info:
        check_logits(torch.zeros(1, *GRID.shape), model, 2)
    n = GRID.shape[0]
    assert f"({n} {'class' if n == 1 else 'classes'}, " in str(info.value) and "(1 classes" not in str(info.value)


def test_checkpoints_load_with_weights_only(world, tmp_path):
    dm = BEVDataModule.from_adapter(world, GRID, batch_size=2)
    grid = BEVGrid(x=(0.0, 32.0), y=(-16.0, 16.0), resolution=1.0)
    task = BEVTask(LSSModel(grid=grid, **LSSModel.example_options()), loss="focal", schedule="onecycle")
    trainer = _trainer(max_steps=2, limit_val_batches=0, default_root_dir=tmp_path)
    trainer.fit(task, dm)
    path = tmp_path / "task.ckpt"
    trainer.save_checkpoint(path)
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["vrkit_model"]["class"] == "vrkit_lss.model.LSSModel"
    assert BEVGrid.from_dict(ckpt["vrkit_model"]["grid"]) == grid
    restored = BEVTask.load_from_checkpoint(path, model=LSSModel(grid=grid, **ckpt["vrkit_model"]["options"]))
    assert restored.hparams.loss == "focal"
    for k, v in task.state_dict().items():
        torch.testing.assert_close(restored.state_dict()[k], v)


@pytest.mark.parametrize("schedule", ["cosine", "onecycle", "constant"])
def test_schedules_follow_the_options(world, schedule):
    dm = BEVDataModule.from_adapter(world, GRID, batch_size=2)
    task = BEVTask(ConstantModel(GRID), lr=0.01, schedule=schedule)
    lrs = []

    class Record(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            lrs.append(trainer.optimizers[0].param_groups[0]["lr"])

    trainer = _trainer(max_steps=4, limit_val_batches=0, callbacks=[Record()])
    trainer.fit(task, dm)
    assert isinstance(trainer.optimizers[0], torch.optim.AdamW)
    expected = {
        "constant": [0.01] * 4,
        "cosine": [0.01 * (1 + math.cos(math.pi * k / 4)) / 2 for k in range(4)],
        # One-cycle (CVT's): starts at lr / 10, peaks at 30%, ends at lr / 10 / 10.
        "onecycle": [0.001, None, None, 0.0001],
    }[schedule]
    assert len(lrs) == 4
    for got, want in zip(lrs, expected):
        if want is not None:
            assert got == pytest.approx(want, rel=1e-6)
    if schedule == "onecycle":
        assert max(lrs) > 0.005


def test_bad_options_are_refused():
    with pytest.raises(ConfigError, match="loss"):
        BEVTask(ConstantModel(GRID), loss="dice")
    with pytest.raises(ConfigError, match="schedule"):
        BEVTask(ConstantModel(GRID), schedule="step")
    with pytest.raises(ConfigError, match="BEVModel"):
        BEVTask(torch.nn.Linear(2, 2))


def test_lss_learns_on_rendered_boxes():
    """A short run on frames with rendered cars: the training loss falls clearly."""
    torch.manual_seed(0)
    world = ToyBoxWorld(num_frames=16, rig=toy_rig(width=64, height=32), cars=(6, 10))
    frames = [world.frames("train")[i] for i in range(16)]
    grid = BEVGrid(x=(0.0, 32.0), y=(-16.0, 16.0), resolution=1.0)
    dm = BEVDataModule(grid, frames, batch_size=4)
    model = LSSModel(grid=grid, stride=8, depth=(2.0, 34.0, 2.0), channels=8, bev_channels=8)
    task = BEVTask(model, lr=1e-2, schedule="constant")
    losses = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            losses.append(float(outputs["loss"]))

    _trainer(max_steps=24, limit_val_batches=0, callbacks=[Record()]).fit(task, dm)
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.7 * first, (first, last)


def test_validation_logs_one_iou_per_set(world):
    frames = world.frames("val")
    dm = BEVDataModule(GRID, world.frames("train"), val={"a": frames, "b": frames}, batch_size=2)
    trainer = _trainer(max_epochs=1, limit_train_batches=1, num_sanity_val_steps=0)
    trainer.fit(BEVTask(ConstantModel(GRID)), dm)
    metrics = trainer.callback_metrics
    assert {"val/iou/a", "val/iou/b", "val/loss/a", "val/loss/b"} <= set(metrics)
    assert float(metrics["val/iou/a"]) == pytest.approx(float(metrics["val/iou/b"]))


def test_training_without_validation_sets(world):
    dm = BEVDataModule(GRID, world.frames("train"), batch_size=2)
    trainer = _trainer(max_epochs=1)
    trainer.fit(BEVTask(ConstantModel(GRID)), dm)
    assert trainer.global_step == 2


def test_each_test_run_takes_its_sets_from_its_datamodule(world):
    task = BEVTask(ConstantModel(GRID))
    first = BEVDataModule(GRID, test={"x": world.frames("test")}, batch_size=2)
    second = BEVDataModule(GRID, test={"y": world.frames("test"), "z": world.frames("val")}, batch_size=2)
    assert [set(r) for r in _trainer().test(task, first, verbose=False)] == [{"test/iou/x"}]
    assert [set(r) for r in _trainer().test(task, second, verbose=False)] == [{"test/iou/y"}, {"test/iou/z"}]


@pytest.mark.parametrize("logit, expected", [(0.3, 1.0), (-0.3, 0.0), (2.0, 1.0)])
def test_iou_thresholds_logits_at_zero_even_when_all_lie_in_0_1(logit, expected):
    """A batch of logits all in [0, 1] must not be read as probabilities (BinaryJaccardIndex's rule)."""
    task = BEVTask(ConstantModel(GRID, value=logit), eval_names=["test"])
    target = torch.ones(2, *GRID.shape)
    task._update_iou(task.test_iou[0], torch.full_like(target, logit), target, None)
    assert task.test_iou[0][0].compute().item() == pytest.approx(expected)


def test_adam_is_the_l2_weight_decay_optimiser():
    adam = BEVTask(ConstantModel(GRID), optimizer="adam", weight_decay=0.1, schedule="constant")
    adamw = BEVTask(ConstantModel(GRID), weight_decay=0.1, schedule="constant")
    assert type(adam.configure_optimizers()) is torch.optim.Adam
    assert type(adamw.configure_optimizers()) is torch.optim.AdamW
    with pytest.raises(ConfigError, match="unknown optimizer 'sgd'"):
        BEVTask(ConstantModel(GRID), optimizer="sgd")
