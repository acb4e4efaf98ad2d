"""Lift-Splat-Shoot (Philion and Fidler, ECCV 2020) as a vrkit BEV model."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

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


class Blur(nn.Module):
    """A fixed binomial ``[1, 2, 1] x [1, 2, 1] / 16`` low-pass per channel, stride 1 (zero padding).

    Put before a stride-2 layer it is Zhang's anti-aliased downsampling ("Making convolutional
    networks shift-invariant again", ICML 2019): the kernel's response is zero at the Nyquist
    frequency, so the period-2 content that subsampling would fold into the coarse map is removed
    first. No parameters and no state-dict entries.
    """

    def __init__(self, channels: int):
        super().__init__()
        k = torch.tensor([1.0, 2.0, 1.0])
        self.register_buffer("kernel", (torch.outer(k, k) / 16.0).expand(channels, 1, 3, 3).contiguous(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.conv2d(x, self.kernel.to(x.dtype), padding=1, groups=x.shape[1])


class BEVEncoder(nn.Module):
    """A small U-net on the pooled BEV features: two stride-2 residual stages and two ``UpBlock``s.

    ``[B, cin, X, Y] -> [B, classes, X, Y]`` (LSS uses ResNet-18's first layers here). With
    ``antialias`` each stride-2 stage reads a blurred input (:class:`Blur`; same weights and keys).
    """

    def __init__(self, cin: int, width: int, classes: int, antialias: bool = False):
        super().__init__()
        self.stem = ConvNormAct(cin, width)
        self.down1 = BasicBlock(width, 2 * width, 2)
        self.down2 = BasicBlock(2 * width, 4 * width, 2)
        self.up1 = UpBlock(4 * width, 2 * width, 2 * width)
        self.up2 = UpBlock(2 * width, width, width)
        self.head = nn.Conv2d(width, classes, 1)
        self.antialias = antialias
        if antialias:
            self.blur1, self.blur2 = Blur(width), Blur(2 * width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0 = self.stem(x)
        x1 = self.down1(self.blur1(x0) if self.antialias else x0)
        x2 = self.down2(self.blur2(x1) if self.antialias else x1)
        return self.head(self.up2(self.up1(x2, x1), x0))


VARIANTS = ("compact", "reference")
#: The published configuration (``dbound``, ``camC``, ``final_dim`` as W x H; ``zbound`` is z_range's default).
REFERENCE = {"depth": (4.0, 45.0, 1.0), "channels": 64, "image_size": (352, 128)}
_COMPACT_ONLY = ("backbone", "backbone_size", "backbone_weights", "stride", "bev_channels", "depth_spread", "bev_antialias")
_REFERENCE_ONLY = ("pretrained", "image_size")


class LSSModel(BEVModel):
    """Lift (per-pixel categorical depth x context), splat (sum into BEV pillars), then a BEV encoder.

    Two variants share the lift-splat-encode structure and the cached pooling:

    - ``variant="compact"`` (default): vrkit's own small network for CPUs, trained from scratch
      (a compact trunk, a 2-stage BEV U-net).
    - ``variant="reference"``: the published network of Philion & Fidler's code, layer for layer
      and with its state-dict keys (``camencode.trunk._blocks.0...``, ``bevencode.layer1...``,
      ``dx``, ``bx``, ``nx``, ``frustum``), so an official checkpoint (``model525000.pt``) loads
      strictly. Its frustum and BEV cell assignment are the official ones, which *truncate*
      toward zero instead of flooring (see :mod:`vrkit_lss.reference`). Images are normalised
      with ImageNet statistics inside the model, as the official data loader does; H and W are
      multiples of 32 (the trunk's depth); the grid side is a multiple of 8.

    Args:
        grid: the BEV grid (and classes) to predict.
        variant: ``"compact"`` or ``"reference"``.
        backbone, backbone_size, backbone_weights: (compact) the trunk (see :mod:`vrkit.nn`).
        stride: (compact) the lifted feature map's stride (8 on a CPU; the reference is 16).
        depth: ``(d_min, d_max, step)`` in metres: the depth bins (reference: 4, 45, 1 -> 41).
        channels: context channels lifted per depth (reference: 64).
        bev_channels: (compact) width of the BEV encoder.
        z_range: height band of the pillars in metres (LSS's ``zbound``: -10, 10, one bin).
        pooling: ``"sparse"`` (default: no depth x context outer product), ``"segment"`` or
            ``"index_add"``; the same sums (see :mod:`vrkit_lss.pooling`).
        depth_spread: (compact) sub-points each depth bin is splatted at, spread evenly over
            the bin (``FrustumPooler``'s ``spread``; default 1, one point per bin as in the
            official LSS). With bins coarser than the cells, 1 fills only every
            ``step / resolution``-th row of cells ahead of a forward camera, in a phase set by
            the camera's position; ``ceil(step / resolution)`` (2 for 1 m bins on 0.5 m cells)
            fills every row, for about that factor in pooling time.
        bev_antialias: (compact) blur before each stride-2 stage of the BEV encoder (default
            true; see :class:`Blur`). Without it the encoder is translation-equivariant for
            shifts of 4 cells only, and trained on the phase-locked splat above it lost 70-90 %
            of its IoU when the camera moved 0.5, 1.0 or 1.5 m forward with correct extrinsics
            (issue 14). Compact checkpoints trained before this option need ``false``.
        pretrained: (reference) ImageNet weights of the EfficientNet-B0 trunk: a local
            efficientnet-pytorch weights file, or ``true`` to download them (needs internet).
        image_size: (reference) ``[W, H]`` of the official ``frustum`` entry (``final_dim``,
            default 352 x 128); inputs of another size get their own frustum by the same rule.

    Shapes:
        ``images [B, N, 3, H, W]``, ``intrinsics [B, N, 3, 3]``, ``extrinsics [B, N, 4, 4]``
        -> logits ``[B, C, X, Y]``. H and W are multiples of ``image_stride``.

    Example:
        >>> grid = BEVGrid(x=(0.0, 16.0), y=(-8.0, 8.0), resolution=1.0)
        >>> model = LSSModel(grid=grid, **LSSModel.example_options())
        >>> K = torch.tensor([[32.0, 0, 31.5], [0, 32.0, 15.5], [0, 0, 1]]).expand(1, 1, 3, 3)
        >>> model(torch.rand(1, 1, 3, 32, 64), K, torch.eye(4).expand(1, 1, 4, 4)).shape
        torch.Size([1, 1, 16, 16])
    """

    image_stride = 8
    #: The reference trunk's classifier head: in the official checkpoints, unused by the network.
    unused_parameters = ("camencode.trunk._conv_head.*", "camencode.trunk._bn1.*", "camencode.trunk._fc.*")

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {"stride": 8, "depth": (2.0, 18.0, 4.0), "channels": 8, "bev_channels": 8}

    @classmethod
    def paper_options(cls) -> dict[str, Any]:
        """The published network (for GPUs; official checkpoints load into it)."""
        return {"variant": "reference"}

    @classmethod
    def required_stride(cls, options: Mapping[str, Any]) -> int:
        if options.get("variant") == "reference":
            return 32
        return int(options.get("stride") or 8)

    @classmethod
    def training_preset(cls, options: Mapping[str, Any]) -> dict[str, Any]:
        """The official LSS training (``src/train.py``): Adam 1e-3, weight decay 1e-7, clip 5, pos_weight 2.13, no schedule."""
        if options.get("variant") != "reference":
            return {}
        return {"train.optimizer": "adam", "train.lr": 1e-3, "train.weight_decay": 1e-7, "train.gradient_clip_val": 5.0,
                "train.loss": "bce", "train.pos_weight": 2.13, "train.schedule": "constant"}

    @classmethod
    def options_for_weights(cls, state: Mapping[str, Any]) -> dict[str, Any] | None:
        if "camencode.trunk._conv_stem.weight" in state or "bevencode.layer1.0.conv1.weight" in state:
            hint: dict[str, Any] = {"variant": "reference"}
            frustum = state.get("frustum")
            if isinstance(frustum, torch.Tensor) and frustum.dim() == 4 and frustum.shape[-1] == 3:
                hint["image_size"] = [int(round(float(frustum[0, 0, -1, 0]))) + 1, int(round(float(frustum[0, -1, 0, 1]))) + 1]
            return hint
        if "backbone.stem.0.weight" in state or "bev_encoder.head.weight" in state:
            return {"variant": "compact"}
        return None

    def __init__(
        self,
        grid: BEVGrid,
        variant: str = "compact",
        backbone: str | None = None,
        backbone_size: str | None = None,
        backbone_weights: str | None = None,
        stride: int | None = None,
        depth: Sequence[float] | None = None,
        channels: int | None = None,
        bev_channels: int | None = None,
        z_range: Sequence[float] = (-10.0, 10.0),
        pooling: str = "sparse",
        pretrained: bool | str | None = None,
        image_size: Sequence[int] | None = None,
        depth_spread: int | None = None,
        bev_antialias: bool | None = None,
    ):
        super().__init__(grid)
        if variant not in VARIANTS:
            raise ConfigError(f"unknown variant {variant!r}; expected one of {list(VARIANTS)}", key="model.options.variant")
        given = dict(backbone=backbone, backbone_size=backbone_size, backbone_weights=backbone_weights, stride=stride,
                     bev_channels=bev_channels, pretrained=pretrained, image_size=image_size, depth_spread=depth_spread,
                     bev_antialias=bev_antialias)
        foreign = _REFERENCE_ONLY if variant == "compact" else _COMPACT_ONLY
        for name in foreign:
            if given[name] is not None:
                raise ConfigError(f"option {name!r} does not apply to variant {variant!r}", key=f"model.options.{name}")
        self.variant = variant
        if variant == "reference":
            depth = REFERENCE["depth"] if depth is None else depth
            channels = REFERENCE["channels"] if channels is None else channels
        else:
            depth = (4.0, 49.0, 1.0) if depth is None else depth
            channels = 32 if channels is None else channels
        if len(depth) != 3 or not (0 < depth[0] < depth[1] and depth[2] > 0):
            raise ConfigError(f"depth must be (d_min, d_max, step) with 0 < d_min < d_max, step > 0; got {list(depth)}", key="model.depth")
        depths = depth_values(*depth)
        self.num_depths = len(depths)
        self.channels = channels
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)
        if variant == "reference":
            self._build_reference(grid, depths, tuple(depth), channels, tuple(z_range), pooling, pretrained, image_size)
        else:
            self._build_compact(grid, depths, tuple(depth), channels, tuple(z_range), pooling, backbone or "resnet",
                                backbone_size or "small", backbone_weights, 8 if stride is None else stride, 16 if bev_channels is None else bev_channels,
                                depth_spread, bev_antialias)

    def _build_compact(self, grid, depths, depth, channels, z_range, pooling, backbone, backbone_size, backbone_weights, stride, bev_channels, depth_spread=None, bev_antialias=None) -> None:
        if stride not in (4, 8, 16):
            raise ConfigError(f"stride must be 4, 8 or 16, got {stride}", key="model.stride")
        depth_spread = 1 if depth_spread is None else depth_spread
        bev_antialias = True if bev_antialias is None else bool(bev_antialias)
        if int(depth_spread) != depth_spread or depth_spread < 1:
            raise ConfigError(f"depth_spread must be a positive integer, got {depth_spread!r}", key="model.options.depth_spread")
        depth_spread = int(depth_spread)
        self.options = dict(backbone=backbone, backbone_size=backbone_size, stride=stride, depth=depth, channels=channels, bev_channels=bev_channels, z_range=z_range, pooling=pooling,
                            depth_spread=depth_spread, bev_antialias=bev_antialias)
        self.image_stride = stride
        self.stride = stride
        self.backbone = build_backbone(backbone, size=backbone_size, max_stride=2 * stride, weights=backbone_weights)
        fine, coarse = self.backbone.channels_at(stride), self.backbone.channels_at(2 * stride)
        width = max(2 * channels, 32)
        self.up = UpBlock(coarse, fine, width)
        self.depthnet = nn.Conv2d(width, self.num_depths + channels, 1)
        self.pooler = FrustumPooler(grid, depths, stride, z_range, method=pooling, spread=depth_spread, step=depth[2])
        self.bev_encoder = BEVEncoder(channels, bev_channels, grid.shape[0], antialias=bev_antialias)

    def _build_reference(self, grid, depths, depth, channels, z_range, pooling, pretrained, image_size) -> None:
        from vrkit_lss import reference as ref

        ref.check_reference_config(grid, z_range)
        image_size = tuple(int(v) for v in (REFERENCE["image_size"] if image_size is None else image_size))
        if len(image_size) != 2 or any(v <= 0 or v % 32 for v in image_size):
            raise ConfigError(f"image_size must be [W, H], multiples of 32, got {list(image_size)}", key="model.options.image_size")
        self.options = dict(variant="reference", depth=depth, channels=channels, z_range=z_range, pooling=pooling, image_size=image_size)
        self.image_stride = 32
        self.stride = 16  # the official downsample: features at stride 16
        # Declared in the official order, so state_dict() lists keys as the official checkpoints do.
        dx, bx, nx = ref.grid_state(grid, z_range)
        if int(nx[2]) != 1:
            raise ConfigError(f"the reference LSS pools one height bin; z_range {list(z_range)} must be one interval", key="model.options.z_range")
        self.register_buffer("dx", dx)
        self.register_buffer("bx", bx)
        self.register_buffer("nx", nx)
        self.register_buffer("frustum", ref.reference_frustum(image_size, self.stride, depths))
        self.camencode = ref.CamEncode(self.num_depths, channels, pretrained)
        self.bevencode = ref.BevEncode(channels, grid.shape[0])
        self.pooler = ref.ReferencePooler(grid, depths, self.stride, z_range, method=pooling)
        self.register_load_state_dict_pre_hook(_check_reference_state)

    def lift(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-camera depth distribution ``[B, N, D, h, w]`` and context ``[B, N, C, h, w]``."""
        b, n, _, H, W = images.shape
        x = (images.reshape(b * n, 3, H, W) - self.mean) / self.std
        if self.variant == "reference":
            depth, context = self.camencode(x)
        else:
            feats = self.backbone(x)
            k = self.backbone.strides.index(self.stride)
            y = self.depthnet(self.up(feats[k + 1], feats[k]))
            depth = y[:, : self.num_depths].softmax(1)
            context = y[:, self.num_depths :]
        h, w = depth.shape[-2:]
        return depth.reshape(b, n, self.num_depths, h, w), context.reshape(b, n, self.channels, h, w)

    def splat(self, depth: torch.Tensor, context: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """Outer product of depth and context, summed into BEV pillars: ``[B, C, X, Y]``."""
        return self.pooler.pool(depth, context, intrinsics, extrinsics, image_size)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
        depth, context = self.lift(images)
        image_size = (images.shape[-1], images.shape[-2])
        bev = self.splat(depth, context, intrinsics, extrinsics, image_size)
        return self.bevencode(bev) if self.variant == "reference" else self.bev_encoder(bev)


def _check_reference_state(module: LSSModel, state: dict, prefix: str, *args: Any) -> None:
    from vrkit_lss.reference import check_grid_state

    check_grid_state(state, prefix, {k: getattr(module, k) for k in ("dx", "bx", "nx", "frustum")})
