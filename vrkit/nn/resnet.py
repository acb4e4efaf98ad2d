"""ResNet blocks with torchvision's module names, for the published BEV networks.

The official LSS builds its BEV encoder from ``torchvision``'s ResNet-18 (layers 1-3) and CVT
refines its BEV queries with torchvision ``Bottleneck`` blocks, so their checkpoints hold
torchvision's key names (``layer1.0.conv1.weight``, ``downsample.0.weight``, ...). torchvision's
PyPI wheels do not import beside the CPU torch vrkit is developed on, so these are vrkit's own
blocks, laid out so that the same state dicts load into them.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ResNetBasicBlock", "ResNetBottleneck", "resnet_layer", "init_resnet_"]


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride, 1, bias=False)


def _downsample(cin: int, cout: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and cin == cout:
        return None
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))


class ResNetBasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual (``conv1, bn1, conv2, bn2, downsample``)."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = _conv3x3(inplanes, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = _downsample(inplanes, planes, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class ResNetBottleneck(nn.Module):
    """1x1 reduce, 3x3, 1x1 expand (x4), with a residual (``conv1..3, bn1..3, downsample``)."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        width = planes
        self.conv1 = nn.Conv2d(inplanes, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = _conv3x3(width, width, stride)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(inplanes, planes * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


def resnet_layer(inplanes: int, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
    """A ResNet stage of basic blocks (torchvision's ``layerK``); the first one strides and projects."""
    layers = [ResNetBasicBlock(inplanes, planes, stride)]
    layers += [ResNetBasicBlock(planes, planes) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


def init_resnet_(module: nn.Module, *, zero_init_residual: bool = False) -> None:
    """torchvision's ResNet initialisation: He-normal convolutions (fan-out), unit batch norms.

    With ``zero_init_residual`` the last batch norm of every residual branch starts at zero, so
    each block starts as the identity (torchvision's option, which LSS's BEV encoder sets).
    """
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    if zero_init_residual:
        for m in module.modules():
            if isinstance(m, ResNetBasicBlock):
                nn.init.zeros_(m.bn2.weight)
            elif isinstance(m, ResNetBottleneck):
                nn.init.zeros_(m.bn3.weight)
