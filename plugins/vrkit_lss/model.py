"""Lift-Splat-Shoot (Philion and Fidler, ECCV 2020) as a vrkit BEV model."""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torch import nn

from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError
from vrkit.interfaces import BEVModel
from vrkit.nn import BasicBlock, ConvNormAct, UpBlock, build_backbone
from vrkit_lss.pooling import FrustumPooler, depth_values

__all__ = ["LSSModel", "BEVEncoder"]

# ImageNet statistics: the usual input normalisation, harmless for from-scratch training too.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class BEVEncoder(nn.Module):
    """A small U-net on the pooled BEV features: two stride-2 residual stages and two ``UpBlock``s.

    ``[B, cin, X, Y] -> [B, classes, X, Y]`` (LSS uses ResNet-18's first layers here).
    """

    def __init__(self, cin: int, width: int, classes: int):
        super().__init__()
        self.stem = ConvNormAct(cin, width)
        self.down1 = BasicBlock(width, 2 * width, 2)
        self.down2 = BasicBlock(2 * width, 4 * width, 2)
        self.up1 = UpBlock(4 * width, 2 * width, 2 * width)
        self.up2 = UpBlock(2 * width, width, width)
        self.head = nn.Conv2d(width, classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0 = self.stem(x)
        x1 = self.down1(x0)
        x2 = self.down2(x1)
        return self.head(self.up2(self.up1(x2, x1), x0))


class LSSModel(BEVModel):
    """Lift (per-pixel categorical depth x context), splat (sum into BEV pillars), then a BEV U-net.

    Args:
        grid: the BEV grid (and classes) to predict.
        backbone: ``"resnet"`` or ``"efficientnet"`` (see :mod:`vrkit.nn`).
        backbone_size: the backbone's preset (``"small"``, ``"resnet18"``, ``"b0"``, ...).
        backbone_weights: optional file with the backbone's own state dict.
        stride: the lifted feature map's stride (8 on a CPU, 16 in the paper); it merges the
            backbone's features at ``stride`` and ``2 * stride``.
        depth: ``(d_min, d_max, step)`` in metres: the depth hypotheses (LSS: 4, 45, 1 -> 41 bins).
        channels: context channels lifted per depth (LSS: 64).
        bev_channels: width of the BEV encoder.
        z_range: height band of the pillars (metres).
        pooling: ``"segment"`` (default) or ``"index_add"``: how the cached assignment is summed
            (same result; see :mod:`vrkit_lss.pooling`).

    Shapes:
        ``images [B, N, 3, H, W]``, ``intrinsics [B, N, 3, 3]``, ``extrinsics [B, N, 4, 4]``
        -> logits ``[B, C, X, Y]``. H and W are multiples of ``stride``.

    Example:
        >>> grid = BEVGrid(x=(0.0, 16.0), y=(-8.0, 8.0), resolution=1.0)
        >>> model = LSSModel(grid=grid, **LSSModel.example_options())
        >>> K = torch.tensor([[32.0, 0, 31.5], [0, 32.0, 15.5], [0, 0, 1]]).expand(1, 1, 3, 3)
        >>> model(torch.rand(1, 1, 3, 32, 64), K, torch.eye(4).expand(1, 1, 4, 4)).shape
        torch.Size([1, 1, 16, 16])
    """

    image_stride = 8

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {"stride": 8, "depth": (2.0, 18.0, 4.0), "channels": 8, "bev_channels": 8}

    @classmethod
    def paper_options(cls) -> dict[str, Any]:
        """Options close to the LSS paper's (stride 16, 41 depth bins, 64 channels); for GPUs."""
        return {"backbone": "efficientnet", "backbone_size": "b0", "stride": 16, "depth": (4.0, 45.0, 1.0), "channels": 64, "bev_channels": 64}

    def __init__(
        self,
        grid: BEVGrid,
        backbone: str = "resnet",
        backbone_size: str = "small",
        backbone_weights: str | None = None,
        stride: int = 8,
        depth: Sequence[float] = (4.0, 49.0, 1.0),
        channels: int = 32,
        bev_channels: int = 16,
        z_range: Sequence[float] = (-10.0, 10.0),
        pooling: str = "segment",
    ):
        super().__init__(grid)
        if stride not in (4, 8, 16):
            raise ConfigError(f"stride must be 4, 8 or 16, got {stride}", key="model.stride")
        if len(depth) != 3 or not (0 < depth[0] < depth[1] and depth[2] > 0):
            raise ConfigError(f"depth must be (d_min, d_max, step) with 0 < d_min < d_max, step > 0; got {list(depth)}", key="model.depth")
        self.options = dict(backbone=backbone, backbone_size=backbone_size, stride=stride, depth=tuple(depth), channels=channels, bev_channels=bev_channels, z_range=tuple(z_range), pooling=pooling)
        self.image_stride = stride
        self.stride = stride
        self.backbone = build_backbone(backbone, size=backbone_size, max_stride=2 * stride, weights=backbone_weights)
        fine, coarse = self.backbone.channels_at(stride), self.backbone.channels_at(2 * stride)
        width = max(2 * channels, 32)
        self.up = UpBlock(coarse, fine, width)
        depths = depth_values(*depth)
        self.num_depths = len(depths)
        self.depthnet = nn.Conv2d(width, self.num_depths + channels, 1)
        self.channels = channels
        self.pooler = FrustumPooler(grid, depths, stride, tuple(z_range), method=pooling)
        self.bev_encoder = BEVEncoder(channels, bev_channels, grid.shape[0])
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def lift(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-camera depth distribution ``[B, N, D, h, w]`` and context ``[B, N, C, h, w]``."""
        b, n, _, H, W = images.shape
        x = (images.reshape(b * n, 3, H, W) - self.mean) / self.std
        feats = self.backbone(x)
        k = self.backbone.strides.index(self.stride)
        y = self.depthnet(self.up(feats[k + 1], feats[k]))
        depth = y[:, : self.num_depths].softmax(1)
        context = y[:, self.num_depths :]
        h, w = y.shape[-2:]
        return depth.reshape(b, n, self.num_depths, h, w), context.reshape(b, n, self.channels, h, w)

    def splat(self, depth: torch.Tensor, context: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """Outer product of depth and context, summed into BEV pillars: ``[B, C, X, Y]``."""
        frustum = depth.unsqueeze(-1) * context.permute(0, 1, 3, 4, 2).unsqueeze(2)  # [B, N, D, h, w, C]
        return self.pooler(frustum, intrinsics, extrinsics, image_size)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
        depth, context = self.lift(images)
        image_size = (images.shape[-1], images.shape[-2])
        bev = self.splat(depth, context, intrinsics, extrinsics, image_size)
        return self.bev_encoder(bev)
