"""Losses for BEV segmentation logits, with an optional mask of ignored cells."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from vrkit.errors import ConfigError

__all__ = ["sigmoid_focal_loss", "bev_loss", "LOSSES"]

LOSSES = ("bce", "focal")


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0, alpha: float | None = None) -> torch.Tensor:
    """Element-wise focal loss (Lin et al. 2017) on logits: ``-(1 - p_t)^gamma log p_t``.

    ``alpha`` (if given) weights positives by ``alpha`` and negatives by ``1 - alpha``; CVT uses
    ``gamma = 2`` without alpha. Same shape as the inputs.
    """
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p = torch.sigmoid(logits)
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t).pow(gamma)
    if alpha is not None:
        loss = loss * (alpha * target + (1 - alpha) * (1 - target))
    return loss


def bev_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None = None,
    kind: str = "bce",
    pos_weight: float = 2.13,
    gamma: float = 2.0,
    alpha: float | None = None,
) -> torch.Tensor:
    """Mean loss over the cells where ``mask`` is true (all cells without a mask).

    Args:
        logits, target: ``[B, C, X, Y]``; target in {0, 1}.
        mask: ``[B, C, X, Y]`` bool, False for ignored cells (e.g. barely visible objects).
        kind: ``"bce"`` (with ``pos_weight``, LSS: 2.13) or ``"focal"`` (``gamma``, ``alpha``; CVT).
    """
    if kind == "bce":
        weight = torch.as_tensor(pos_weight, dtype=logits.dtype, device=logits.device)
        loss = F.binary_cross_entropy_with_logits(logits, target, reduction="none", pos_weight=weight)
    elif kind == "focal":
        loss = sigmoid_focal_loss(logits, target, gamma, alpha)
    else:
        raise ConfigError(f"unknown loss {kind!r}; expected one of {list(LOSSES)}", key="task.loss")
    if mask is None:
        return loss.mean()
    return (loss * mask).sum() / mask.sum().clamp(min=1)
