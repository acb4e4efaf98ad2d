"""Small convolutional building blocks shared by the backbones and the BEV decoders."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ConvNormAct", "BasicBlock", "MBConv", "UpBlock"]


class ConvNormAct(nn.Sequential):
    """Conv -> BatchNorm -> activation (ReLU by default), padding keeping ``size / stride``."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, groups: int = 1, act: type[nn.Module] | None = nn.ReLU):
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cout, kernel, stride, kernel // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
        ]
        if act is not None:
            layers.append(act(inplace=True))
        super().__init__(*layers)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs with a residual), optionally strided."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.body = nn.Sequential(ConvNormAct(cin, cout, 3, stride), ConvNormAct(cout, cout, 3, 1, act=None))
        self.skip = (
            nn.Identity() if stride == 1 and cin == cout else ConvNormAct(cin, cout, 1, stride, act=None)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.skip(x), inplace=True)


class MBConv(nn.Module):
    """EfficientNet's inverted residual: expand 1x1, depthwise kxk, squeeze-excite, project 1x1."""

    def __init__(self, cin: int, cout: int, stride: int = 1, expand: int = 4, kernel: int = 3, se_ratio: float = 0.25):
        super().__init__()
        mid = cin * expand
        self.expand = ConvNormAct(cin, mid, 1, act=nn.SiLU) if expand != 1 else nn.Identity()
        self.depthwise = ConvNormAct(mid, mid, kernel, stride, groups=mid, act=nn.SiLU)
        squeezed = max(1, int(cin * se_ratio))
        self.se = nn.Sequential(
            nn.AdaptiveAvgPool2d(1), nn.Conv2d(mid, squeezed, 1), nn.SiLU(inplace=True), nn.Conv2d(squeezed, mid, 1), nn.Sigmoid()
        )
        self.project = ConvNormAct(mid, cout, 1, act=None)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.depthwise(self.expand(x))
        y = self.project(y * self.se(y))
        return y + x if self.residual else y


class UpBlock(nn.Module):
    """Upsample ``x`` to ``skip``'s size, concatenate, two 3x3 convs (the LSS / U-net "Up")."""

    def __init__(self, cin: int, cskip: int, cout: int):
        super().__init__()
        self.conv = nn.Sequential(ConvNormAct(cin + cskip, cout), ConvNormAct(cout, cout))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], 1))
