"""``BEVTask``: the LightningModule that trains and evaluates any :class:`~vrkit.interfaces.BEVModel`."""

from __future__ import annotations

from typing import Any, Sequence

import lightning as L
import torch
from torch import nn
from torchmetrics.classification import BinaryJaccardIndex

from vrkit.errors import ConfigError, PluginFailure, VrkitError
from vrkit.interfaces import BEVModel
from vrkit.training.losses import LOSSES, bev_loss

__all__ = ["BEVTask", "NonFiniteLossError", "SCHEDULES", "OPTIMIZERS", "IGNORE_INDEX", "counted_cells", "check_logits"]


def check_logits(logits: Any, model: BEVModel, batch: int, plugin: str | None = None) -> None:
    """Raise :class:`~vrkit.errors.PluginFailure` unless ``logits`` are finite floats ``[B, C, X, Y]``
    on the model's grid: what the runner checks on a model's first batch, before any loss.
    ``plugin`` names the model in the message (the recipe's ``PluginRef.label``; else its class)."""
    from vrkit._checks import logits_problem

    problem = logits_problem(logits, [batch, *model.grid.shape])
    if problem is not None:
        c, x, y = model.grid.shape
        grid = (f" on the recipe's grid ({c} {'class' if c == 1 else 'classes'}, {x} x {y} cells)"
                if problem.expected.startswith("logits [") else "")
        raise PluginFailure(f"{plugin or f'BEV model {type(model).__name__}'} returned {problem.found} on its first batch "
                            f"(of {batch}); expected {problem.expected}{grid}")

SCHEDULES = ("cosine", "onecycle", "constant")
OPTIMIZERS = ("adamw", "adam")
#: Target value of cells left out of the IoU (barely visible objects under the visibility filter).
IGNORE_INDEX = -1


class NonFiniteLossError(VrkitError, FloatingPointError):
    """The training loss became NaN or infinite; training stops at that step."""


def counted_cells(target: torch.Tensor, visibility: torch.Tensor, min_visibility: float) -> torch.Tensor:
    """The visibility filter: bool mask of the cells that count in the loss and the IoU.

    Empty cells always count; a labelled cell counts when the most visible object covering it
    is at least ``min_visibility`` visible. Shapes: ``target``, ``visibility`` ``[B, C, X, Y]``.
    """
    return (target == 0) | (visibility.to(target.device) >= min_visibility)


class BEVTask(L.LightningModule):
    """Loss, optimiser, schedule and per-rig IoU around a BEV model.

    Args:
        model: any :class:`BEVModel`.
        loss: ``"bce"`` (with ``pos_weight``; LSS) or ``"focal"`` (``focal_gamma``, ``focal_alpha``; CVT).
        optimizer: ``"adamw"`` (decoupled weight decay; CVT's) or ``"adam"`` (L2 weight decay; LSS's).
        lr, weight_decay: the optimiser's (LSS: Adam 1e-3 and 1e-7; CVT: AdamW 4e-3 with one-cycle).
        schedule: ``"cosine"`` (to 0 over the run), ``"onecycle"`` (CVT's: warm-up 30%, div 10)
            or ``"constant"``; stepped every batch over ``trainer.estimated_stepping_batches``.
        min_visibility: CVT's visibility filter: cells of boxes less visible than this are left
            out of the loss and the IoU (batches need a ``"visibility"`` entry); None keeps all.
        eval_names: names of the evaluation sets in dataloader order; default: the datamodule's
            ``val_names`` / ``eval_names``, else ``"val"`` / ``"test"``.

    Logged: ``train/loss``; ``val/loss`` and ``val/iou/<name>``; ``test/iou/<name>`` (and, with
    several classes, ``test/iou/<name>/<class>``). IoU is dataset-level (torchmetrics
    ``BinaryJaccardIndex`` accumulating a confusion matrix of the decisions logit > 0), one metric per set.

    Checkpoints hold only tensors and plain values (``torch.load(weights_only=True)`` works) and
    a ``"vrkit_model"`` entry naming the model class, its grid and options, so a runner can
    rebuild it; load with ``BEVTask.load_from_checkpoint(path, model=model)``.
    """

    #: How failures name the model (``PluginRef.label``, which the runner sets); None: its class.
    plugin: str | None = None

    def __init__(
        self,
        model: BEVModel,
        *,
        loss: str = "bce",
        pos_weight: float = 2.13,
        focal_gamma: float = 2.0,
        focal_alpha: float | None = None,
        optimizer: str = "adamw",
        lr: float = 1e-3,
        weight_decay: float = 1e-7,
        schedule: str = "cosine",
        min_visibility: float | None = None,
        eval_names: Sequence[str] | None = None,
        val_names: Sequence[str] | None = None,
    ):
        super().__init__()
        if not isinstance(model, BEVModel):
            raise ConfigError(f"BEVTask needs a vrkit BEVModel, got {type(model).__name__}", key="model")
        if loss not in LOSSES:
            raise ConfigError(f"unknown loss {loss!r}; expected one of {list(LOSSES)}", key="task.loss")
        if schedule not in SCHEDULES:
            raise ConfigError(f"unknown schedule {schedule!r}; expected one of {list(SCHEDULES)}", key="task.schedule")
        if optimizer not in OPTIMIZERS:
            raise ConfigError(f"unknown optimizer {optimizer!r}; expected one of {list(OPTIMIZERS)}", key="task.optimizer")
        if not lr > 0:
            raise ConfigError(f"lr must be positive, got {lr}", key="task.lr")
        self.save_hyperparameters(ignore=["model"])
        self.model = model
        self._output_checked = False
        self.class_names = model.grid.class_names
        self._test_names: list[str] | None = list(eval_names) if eval_names is not None else None
        self._val_names: list[str] | None = list(val_names) if val_names is not None else None
        self.test_iou = nn.ModuleList()
        self.val_iou = nn.ModuleList()
        if self._test_names is not None:
            self._build_metrics(self.test_iou, self._test_names)
        if self._val_names is not None:
            self._build_metrics(self.val_iou, self._val_names)

    # -- metrics ---------------------------------------------------------------------------------

    def _build_metrics(self, holder: nn.ModuleList, names: Sequence[str]) -> None:
        """One metric per set (all classes together), plus one per class when there are several."""
        if len(set(names)) != len(names):
            raise ConfigError(f"evaluation set names must be unique, got {list(names)}", key="eval_names")
        per_class = len(self.class_names) if len(self.class_names) > 1 else 0
        for _ in names:
            holder.append(nn.ModuleList(BinaryJaccardIndex(ignore_index=IGNORE_INDEX) for _ in range(1 + per_class)))

    def setup(self, stage: str) -> None:
        # Without explicit names, each run takes its sets from the datamodule it is given.
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if not self.hparams.eval_names:
            names = list(getattr(dm, "eval_names", None) or ["test"])
            if names != self._test_names:
                self._test_names, self.test_iou = names, nn.ModuleList()
                self._build_metrics(self.test_iou, names)
        if not self.hparams.val_names:
            names = list(getattr(dm, "val_names", None) or ["val"])
            if names != self._val_names:
                self._val_names, self.val_iou = names, nn.ModuleList()
                self._build_metrics(self.val_iou, names)

    @property
    def eval_names(self) -> list[str]:
        return list(self._test_names or [])

    # -- steps -----------------------------------------------------------------------------------

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
        return self.model(images, intrinsics, extrinsics)

    def _targets(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Labels and the mask of cells that count (None: all)."""
        target = batch["bev"].float()
        if self.hparams.min_visibility is None:
            return target, None
        if "visibility" not in batch:
            raise ConfigError("min_visibility is set but the batch has no 'visibility' entry", key="task.min_visibility")
        return target, counted_cells(target, batch["visibility"], self.hparams.min_visibility)

    def _loss(self, logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        h = self.hparams
        return bev_loss(logits, target, mask, h.loss, h.pos_weight, h.focal_gamma, h.focal_alpha)

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        logits = self(batch["images"], batch["intrinsics"], batch["extrinsics"])
        if not self._output_checked:  # the first batch: a wrong shape must not end in a loss-shape traceback
            check_logits(logits, self.model, batch["images"].shape[0], self.plugin)
            self._output_checked = True
        target, mask = self._targets(batch)
        loss = self._loss(logits, target, mask)
        if not torch.isfinite(loss):
            raise NonFiniteLossError(
                f"training loss is {loss.item()} at step {self.global_step} (epoch {self.current_epoch}, batch {batch_idx}); "
                "training stopped: lower the learning rate, enable gradient clipping or check the inputs"
            )
        self.log("train/loss", loss, prog_bar=True, batch_size=target.shape[0])
        return loss

    def _update_iou(self, metrics: nn.ModuleList, logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> None:
        t = target.long()
        if mask is not None:
            t = torch.where(mask, t, torch.full_like(t, IGNORE_INDEX))
        # Hard decisions, not logits: BinaryJaccardIndex applies a sigmoid only when some value lies
        # outside [0, 1], so a batch of logits all in [0, 1] would be thresholded at 0.5, not at 0.
        pred = (logits > 0).long()
        metrics[0].update(pred, t)
        for c, m in enumerate(metrics[1:]):
            m.update(pred[:, c], t[:, c])

    def _log_iou(self, prefix: str, name: str, metrics: nn.ModuleList, batch_size: int) -> None:
        kw = dict(on_step=False, on_epoch=True, add_dataloader_idx=False, batch_size=batch_size)
        self.log(f"{prefix}/iou/{name}", metrics[0], **kw)
        for cls, m in zip(self.class_names, metrics[1:]):
            self.log(f"{prefix}/iou/{name}/{cls}", m, **kw)

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        logits = self(batch["images"], batch["intrinsics"], batch["extrinsics"])
        target, mask = self._targets(batch)
        b = target.shape[0]
        name = self._val_names[dataloader_idx]
        self.log(f"val/loss/{name}" if len(self._val_names) > 1 else "val/loss", self._loss(logits, target, mask), add_dataloader_idx=False, batch_size=b)
        self._update_iou(self.val_iou[dataloader_idx], logits, target, mask)
        self._log_iou("val", name, self.val_iou[dataloader_idx], b)

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        logits = self(batch["images"], batch["intrinsics"], batch["extrinsics"])
        target, mask = self._targets(batch)
        if dataloader_idx >= len(self._test_names):
            raise ConfigError(f"test dataloader {dataloader_idx} has no name; eval_names is {self._test_names}", key="eval_names")
        self._update_iou(self.test_iou[dataloader_idx], logits, target, mask)
        self._log_iou("test", self._test_names[dataloader_idx], self.test_iou[dataloader_idx], target.shape[0])

    # -- optimisation ------------------------------------------------------------------------------

    def configure_optimizers(self):
        h = self.hparams
        # hparams of checkpoints written before the optimizer option existed hold no "optimizer".
        optimizer = torch.optim.Adam if h.get("optimizer", "adamw") == "adam" else torch.optim.AdamW
        opt = optimizer(self.parameters(), lr=h.lr, weight_decay=h.weight_decay)
        if h.schedule == "constant":
            return opt
        total = max(int(self.trainer.estimated_stepping_batches), 1)
        if h.schedule == "cosine":
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total)
        else:
            sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=h.lr, total_steps=total, pct_start=0.3, div_factor=10, final_div_factor=10)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    # -- checkpoints -------------------------------------------------------------------------------

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        cls = type(self.model)
        checkpoint["vrkit_model"] = {
            "class": f"{cls.__module__}.{cls.__qualname__}",
            "grid": self.model.grid.to_dict(),
            "options": _plain(getattr(self.model, "options", {})),
        }


def _plain(value: Any) -> Any:
    """``value`` with tuples turned into lists and non-plain leaves into strings (weights_only-safe)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)
