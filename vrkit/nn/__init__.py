"""Network pieces shared by vrkit's BEV model plugins: backbones by name, small blocks, and the precision they train in."""

from vrkit.nn.backbones import BACKBONES, Backbone, EfficientNetBackbone, ResNetBackbone, build_backbone, load_weights
from vrkit.nn.blocks import BasicBlock, ConvNormAct, MBConv, UpBlock

__all__ = [
    "BACKBONES",
    "Backbone",
    "ResNetBackbone",
    "EfficientNetBackbone",
    "build_backbone",
    "load_weights",
    "BasicBlock",
    "ConvNormAct",
    "MBConv",
    "UpBlock",
]
