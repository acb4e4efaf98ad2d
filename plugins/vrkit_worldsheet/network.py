"""The lattice predictor: an image encoder whose features are sampled at the lattice vertices."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from vrkit.nn import ConvNormAct, build_backbone

__all__ = ["LatticePredictor"]

# ImageNet-like statistics: centres [0, 1] images for a network trained from scratch.
_MEAN, _STD = 0.45, 0.225


class LatticePredictor(nn.Module):
    """Predicts a raw depth value and a raw 2D offset per lattice vertex.

    A vrkit backbone (strides 4, 8, 16) is fused top-down at stride 4, bilinearly sampled at the
    ``rows x cols`` vertex positions (corners on the image corners, as the lattice), joined with
    the vertices' normalised image coordinates (driving scenes' depth depends strongly on the
    image row) and mapped by a small head to 3 channels: the depth logit and the offset logits.

    Shapes:
        ``images [B, 3, H, W]`` in [0, 1] -> ``(depth_logit [B, rows, cols], offset_logit [B, rows, cols, 2])``.

    Args:
        rows, cols: lattice size.
        backbone, size: a :func:`vrkit.nn.build_backbone` name and size preset.
        width: channels of the fused features.
        init_logit: bias of the depth logit, so an untrained network predicts a sensible depth.
    """

    def __init__(self, rows: int, cols: int, backbone: str = "resnet", size: str = "small", width: int = 32, init_logit: float = 0.0):
        super().__init__()
        self.rows, self.cols = int(rows), int(cols)
        self.encoder = build_backbone(backbone, size=size, max_stride=16)
        self.lateral = nn.ModuleList(nn.Conv2d(c, width, 1) for c in self.encoder.channels)
        self.fuse = ConvNormAct(width, width, 3)
        self.head = nn.Sequential(ConvNormAct(width + 2, width, 3), nn.Conv2d(width, 3, 1))
        nn.init.zeros_(self.head[-1].weight)
        with torch.no_grad():
            self.head[-1].bias.copy_(torch.tensor([float(init_logit), 0.0, 0.0]))

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feats = self.encoder((images - _MEAN) / _STD)
        x = self.lateral[-1](feats[-1])
        for lat, f in zip(reversed(self.lateral[:-1]), reversed(feats[:-1])):
            x = lat(f) + F.interpolate(x, size=f.shape[-2:], mode="bilinear", align_corners=False)
        x = self.fuse(x)
        # align_corners=True puts the corner samples on the corner features, like the lattice's corners.
        x = F.interpolate(x, size=(self.rows, self.cols), mode="bilinear", align_corners=True)
        v = torch.linspace(-1, 1, self.rows, dtype=x.dtype, device=x.device)
        u = torch.linspace(-1, 1, self.cols, dtype=x.dtype, device=x.device)
        coords = torch.stack(torch.meshgrid(v, u, indexing="ij"))[None].expand(x.shape[0], -1, -1, -1)
        out = self.head(torch.cat([x, coords], 1))
        return out[:, 0], out[:, 1:].permute(0, 2, 3, 1)


def depth_logit(depth: float | torch.Tensor, near: float, far: float):
    """The inverse of :func:`vrkit.render.mesh.inverse_depth`: the logit giving ``depth``."""
    if isinstance(depth, torch.Tensor):
        s = ((1.0 / depth - 1.0 / far) / (1.0 / near - 1.0 / far)).clamp(1e-4, 1 - 1e-4)
        return torch.log(s / (1 - s))
    s = min(max((1.0 / depth - 1.0 / far) / (1.0 / near - 1.0 / far), 1e-4), 1 - 1e-4)
    return math.log(s / (1 - s))
