"""Photometric and depth losses of the paper's Eq. 1-2, with Monodepth2's SSIM, minimum and automasking."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["ssim", "photometric_error", "combine_errors", "masked_mean"]


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM ``[B, C, H, W]`` of ``x`` and ``y`` in [0, 1] (3x3 mean window, reflection padding).

    The constants are Monodepth2's (C1 = 0.01^2, C2 = 0.03^2).
    """
    c1, c2 = 0.01**2, 0.03**2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    pool = lambda t: F.avg_pool2d(t, 3, 1)
    mx, my = pool(x), pool(y)
    sx, sy, sxy = pool(x * x) - mx * mx, pool(y * y) - my * my, pool(x * y) - mx * my
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sx + sy + c2))


def photometric_error(pred: torch.Tensor, target: torch.Tensor, use_ssim: bool) -> torch.Tensor:
    """``[B, 1, H, W]``: L1, or 0.85 SSIM loss + 0.15 L1 (Monodepth2), averaged over channels."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    if not use_ssim:
        return l1
    s = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return 0.85 * s + 0.15 * l1


def combine_errors(errors: torch.Tensor, valid: torch.Tensor, use_min: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Merge per-source errors ``[B, S, H, W]`` with coverage ``valid [B, S, H, W]``.

    Returns ``(error [B, H, W], valid [B, H, W])``: the per-pixel minimum over covered sources
    (``use_min``) or their mean; a pixel counts when any source covers it.
    """
    any_valid = valid.any(1)
    if use_min:
        big = torch.finfo(errors.dtype).max / 4
        err = torch.where(valid, errors, torch.full_like(errors, big)).amin(1)
    else:
        w = valid.to(errors.dtype)
        err = (errors * w).sum(1) / w.sum(1).clamp_min(1)
    return torch.where(any_valid, err, torch.zeros_like(err)), any_valid


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` where ``mask``; 0 (keeping the graph) when the mask is empty."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)
