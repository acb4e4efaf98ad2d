"""Cross-View Transformers (Zhou and Kraehenbuehl, CVPR 2022) as a vrkit BEV model."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError
from vrkit.interfaces import BEVModel
from vrkit.nn import BasicBlock, ConvNormAct, build_backbone

__all__ = ["CVTModel", "CrossViewAttention", "pixel_rays"]

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def pixel_rays(intrinsics: torch.Tensor, extrinsics: torch.Tensor, size: tuple[int, int], stride: int) -> torch.Tensor:
    """Ego-frame directions of the rays through the centres of a feature map's cells.

    Args:
        intrinsics: ``[B, N, 3, 3]``; extrinsics: ``[B, N, 4, 4]`` ``sensor_to_ego``.
        size: ``(h, w)`` of the feature map; stride: its downsampling factor.

    Returns:
        ``[B, N, h * w, 3]``: ``R K^-1 [u, v, 1]``, the offset from the camera centre to the point
        of the ray at unit depth.

    Convention:
        Feature cell ``(r, c)`` stands for pixel ``(c * stride + (stride - 1) / 2, r * stride + (stride - 1) / 2)``,
        pixel centres at integers (OpenCV).
    """
    h, w = size
    dev, dt = intrinsics.device, intrinsics.dtype
    u = torch.arange(w, device=dev, dtype=dt) * stride + (stride - 1) / 2
    v = torch.arange(h, device=dev, dtype=dt) * stride + (stride - 1) / 2
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], -1).reshape(-1, 3)
    M = extrinsics[..., :3, :3] @ torch.linalg.inv(intrinsics)  # [B, N, 3, 3]
    return torch.einsum("bnij,pj->bnpi", M, pix)


class CrossViewAttention(nn.Module):
    """BEV queries attend jointly over all cameras' pixels, with camera-aware positional embeddings.

    The key of a pixel is its image feature plus an embedding of its ray direction, the query of a
    BEV cell its running feature plus an embedding of its ground position, both relative to the
    camera centre's embedding and L2-normalised, as in CVT. The softmax runs over cameras x pixels.

    Shapes:
        - bev ``[B, dim, X', Y']``, bev_xy ``[X' * Y', 2]`` (ego metres)
        - feats ``[B, N, Cf, h, w]``, rays ``[B, N, h * w, 3]``, centres ``[B, N, 3]``
        - returns ``[B, dim, X', Y']``
    """

    def __init__(self, feat_dim: int, dim: int, heads: int, dim_head: int):
        super().__init__()
        self.heads, self.dim_head = heads, dim_head
        self.ray_embed = nn.Linear(3, dim, bias=False)
        self.centre_embed = nn.Linear(3, dim, bias=False)
        self.bev_embed = nn.Linear(2, dim)
        self.feat_key = nn.Sequential(nn.BatchNorm2d(feat_dim), nn.ReLU(), nn.Conv2d(feat_dim, dim, 1, bias=False))
        self.feat_value = nn.Sequential(nn.BatchNorm2d(feat_dim), nn.ReLU(), nn.Conv2d(feat_dim, dim, 1, bias=False))
        inner = heads * dim_head
        self.to_q = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, inner))
        self.to_k = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, inner))
        self.to_v = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, inner))
        self.proj = nn.Linear(inner, dim)
        self.prenorm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.postnorm = nn.LayerNorm(dim)
        self.refine = BasicBlock(dim, dim)

    def forward(self, bev: torch.Tensor, bev_xy: torch.Tensor, feats: torch.Tensor, rays: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        b, dim, qx, qy = bev.shape
        n, cf, h, w = feats.shape[1:]
        c_emb = self.centre_embed(centres)[:, :, None]  # [B, N, 1, dim]
        q_pos = F.normalize(self.bev_embed(bev_xy)[None, None] - c_emb, dim=-1)  # [B, N, Q, dim]
        k_pos = F.normalize(self.ray_embed(rays), dim=-1) - F.normalize(c_emb, dim=-1)
        k_pos = F.normalize(k_pos, dim=-1)  # [B, N, P, dim]
        flat = feats.reshape(b * n, cf, h, w)
        key = k_pos + self.feat_key(flat).reshape(b, n, dim, h * w).transpose(-1, -2)
        value = self.feat_value(flat).reshape(b, n, dim, h * w).transpose(-1, -2)
        x = bev.flatten(2).transpose(1, 2)  # [B, Q, dim]
        query = q_pos + x[:, None]

        def heads(t: torch.Tensor) -> torch.Tensor:  # [B, N, L, H*dh] -> [B, H, N, L, dh]
            return t.unflatten(-1, (self.heads, self.dim_head)).permute(0, 3, 1, 2, 4)

        q, k, v = heads(self.to_q(query)), heads(self.to_k(key)), heads(self.to_v(value))
        logits = torch.einsum("bhnqd,bhnkd->bhqnk", q, k) * self.dim_head**-0.5
        att = logits.flatten(-2).softmax(-1)  # jointly over cameras x pixels
        out = att @ v.flatten(2, 3)  # [B, H, Q, dh]
        z = self.proj(out.permute(0, 2, 1, 3).flatten(2)) + x
        z = self.postnorm(z + self.mlp(self.prenorm(z)))
        return self.refine(z.transpose(1, 2).reshape(b, dim, qx, qy))


class _DecoderBlock(nn.Module):
    """x2 bilinear upsampling, two convolutions, and a residual from the block's input."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.body = nn.Sequential(ConvNormAct(cin, cout), ConvNormAct(cout, cout, act=None))
        self.skip = nn.Conv2d(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        return F.relu(self.body(x) + self.skip(x))


VARIANTS = ("compact", "reference")
_COMPACT_ONLY = ("backbone", "backbone_size", "backbone_weights", "scales", "dim", "heads", "dim_head", "upsamples")
_REFERENCE_ONLY = ("pretrained", "center_head", "checkpointing")
#: Keys of a CVT Lightning checkpoint that are not the network (its loss and metric modules).
_NON_NETWORK = ("loss_func.", "metrics.")


class CVTModel(BEVModel):
    """Cross-view attention from a coarse grid of learned BEV queries, then a convolutional decoder.

    Two variants:

    - ``variant="compact"`` (default): vrkit's own small CVT for CPUs, trained from scratch.
    - ``variant="reference"``: the published ``cvt.yaml`` network of Zhou & Kraehenbuehl's code
      (EfficientNet-B4 cut after ``reduction_4``, two scales, 128 x 25 x 25 queries, 4 x 32 heads,
      two bottlenecks per scale, decoder [128, 128, 64], ``bev`` and ``center`` heads) with its
      state-dict keys (``encoder.backbone.layers.0.0.weight``, ...): an official Lightning
      ``.ckpt`` (keys under ``backbone.``) loads strictly (see :mod:`vrkit_cvt.reference`). The
      BEV output is flipped from CVT's image layout to vrkit's ``[C, X, Y]``; the ``center``
      channel is dropped from the output. Images are in [0, 1] and normalised inside, as CVT's.

    Args:
        grid: the BEV grid (and classes) to predict; X and Y divisible by ``2 ** upsamples``
            (reference: 8).
        backbone, backbone_size, backbone_weights: (compact) the image encoder (see :mod:`vrkit.nn`).
        scales: (compact) the backbone strides attended to, one cross-view attention layer each.
        dim, heads, dim_head: (compact) widths of the BEV queries and of the attention.
        upsamples: (compact) decoder doublings from the query grid to the BEV grid.
        pretrained: (reference) ImageNet weights of the EfficientNet-B4 trunk: a local
            efficientnet-pytorch weights file, or ``true`` to download them (needs internet).
        center_head: (reference) whether the head has CVT's ``center`` channel (the published
            vehicle model does; ``cvt.yaml`` alone does not).
        checkpointing: (reference) ``true`` recomputes the trunk's activations in the backward
            pass instead of keeping them, as the official code always does; ``false`` keeps them;
            ``"auto"`` (default) recomputes when they would take more than 1 GB. At 224 x 480,
            batch 4 x 6 cameras, a train step then needs 4.7 GB instead of 9.8 GB, for about 10%
            more time; one image keeps its 0.2 GB and runs 15% faster.

    Shapes:
        ``images [B, N, 3, H, W]``, ``intrinsics [B, N, 3, 3]``, ``extrinsics [B, N, 4, 4]``
        -> logits ``[B, C, X, Y]``. H and W are multiples of ``image_stride``.
    """

    image_stride = 16

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {"scales": (8, 16), "dim": 16, "heads": 2, "dim_head": 8, "upsamples": 2}

    @classmethod
    def paper_options(cls) -> dict[str, Any]:
        """The published network (for GPUs; 224x480 images; official checkpoints load into it)."""
        return {"variant": "reference"}

    @classmethod
    def required_stride(cls, options: Mapping[str, Any]) -> int:
        if options.get("variant") == "reference":
            return 16
        return int(max(options.get("scales") or (8, 16)))

    @classmethod
    def training_preset(cls, options: Mapping[str, Any]) -> dict[str, Any]:
        """The official CVT vehicle training: AdamW 4e-3 (weight decay 1e-7) on a one-cycle schedule,
        clip 5, sigmoid focal loss (gamma 2, no alpha) on the cells of boxes at least 40% visible
        (nuScenes visibility token >= 2)."""
        if options.get("variant") != "reference":
            return {}
        return {"train.optimizer": "adamw", "train.lr": 4e-3, "train.weight_decay": 1e-7, "train.schedule": "onecycle",
                "train.gradient_clip_val": 5.0, "train.loss": "focal", "grid.min_visibility": 0.4}

    @classmethod
    def options_for_weights(cls, state: Mapping[str, Any]) -> dict[str, Any] | None:
        keys = {k[len("backbone."):] if k.startswith("backbone.") else k for k in state}
        if "encoder.backbone.layers.0.0.weight" in keys or "encoder.bev_embedding.learned_features" in keys:
            head = state.get("backbone.to_logits.3.weight", state.get("to_logits.3.weight"))
            hint: dict[str, Any] = {"variant": "reference"}
            if isinstance(head, torch.Tensor):
                hint["center_head"] = bool(head.shape[0] >= 2)
            return hint
        if "bev_query" in keys:
            return {"variant": "compact"}
        return None

    def __init__(
        self,
        grid: BEVGrid,
        variant: str = "compact",
        backbone: str | None = None,
        backbone_size: str | None = None,
        backbone_weights: str | None = None,
        scales: Sequence[int] | None = None,
        dim: int | None = None,
        heads: int | None = None,
        dim_head: int | None = None,
        upsamples: int | None = None,
        pretrained: bool | str | None = None,
        center_head: bool | None = None,
        checkpointing: bool | str | None = None,
    ):
        super().__init__(grid)
        if variant not in VARIANTS:
            raise ConfigError(f"unknown variant {variant!r}; expected one of {list(VARIANTS)}", key="model.options.variant")
        given = dict(backbone=backbone, backbone_size=backbone_size, backbone_weights=backbone_weights, scales=scales, dim=dim,
                     heads=heads, dim_head=dim_head, upsamples=upsamples, pretrained=pretrained, center_head=center_head,
                     checkpointing=checkpointing)
        for name in (_REFERENCE_ONLY if variant == "compact" else _COMPACT_ONLY):
            if given[name] is not None:
                raise ConfigError(f"option {name!r} does not apply to variant {variant!r}", key=f"model.options.{name}")
        self.variant = variant
        if variant == "reference":
            if checkpointing not in (None, True, False, "auto"):
                raise ConfigError(f"checkpointing must be true, false or 'auto', got {checkpointing!r}", key="model.options.checkpointing")
            self._build_reference(grid, pretrained, True if center_head is None else bool(center_head),
                                  "auto" if checkpointing is None else checkpointing)
        else:
            self._build_compact(grid, backbone or "efficientnet", backbone_size or "small", backbone_weights,
                                (8, 16) if scales is None else scales, 64 if dim is None else dim, 4 if heads is None else heads,
                                16 if dim_head is None else dim_head, 2 if upsamples is None else upsamples)

    def _build_compact(self, grid, backbone, backbone_size, backbone_weights, scales, dim, heads, dim_head, upsamples) -> None:
        c, nx, ny = grid.shape
        f = 2**upsamples
        if nx % f or ny % f:
            raise ConfigError(f"the grid's {nx}x{ny} cells must be divisible by 2**upsamples = {f}", key="model.upsamples")
        scales = tuple(int(s) for s in scales)
        if not scales or any(s not in (4, 8, 16, 32) for s in scales):
            raise ConfigError(f"scales must be backbone strides among [4, 8, 16, 32], got {list(scales)}", key="model.scales")
        self.options = dict(backbone=backbone, backbone_size=backbone_size, scales=scales, dim=dim, heads=heads, dim_head=dim_head, upsamples=upsamples)
        self.scales = scales
        self.image_stride = max(scales)
        self.backbone = build_backbone(backbone, size=backbone_size, max_stride=max(scales), weights=backbone_weights)
        self.layers = nn.ModuleList(CrossViewAttention(self.backbone.channels_at(s), dim, heads, dim_head) for s in scales)
        self.query_shape = (nx // f, ny // f)
        self.bev_query = nn.Parameter(0.1 * torch.randn(1, dim, *self.query_shape))
        qres = grid.resolution * f
        xs = grid.x[0] + (torch.arange(self.query_shape[0]) + 0.5) * qres
        ys = grid.y[0] + (torch.arange(self.query_shape[1]) + 0.5) * qres
        # Ground positions of the query cells, scaled to O(1) for the embedding's linear layer.
        xy = torch.stack(torch.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
        self.position_scale = float(max(abs(v) for v in (*grid.x, *grid.y)))
        self.register_buffer("bev_xy", xy / self.position_scale, persistent=False)
        widths = [dim] * upsamples + [max(dim // 2, 8)]  # CVT: 128, 128, 64
        self.decoder = nn.Sequential(*[_DecoderBlock(widths[k], widths[k + 1]) for k in range(upsamples)])
        self.head = nn.Sequential(ConvNormAct(widths[-1], widths[-1]), nn.Conv2d(widths[-1], c, 1))
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def _build_reference(self, grid, pretrained, center_head: bool, checkpointing: bool | str) -> None:
        from vrkit_cvt import reference as ref

        c, nx, ny = grid.shape
        if nx % 8 or ny % 8:
            raise ConfigError(f"the reference CVT decodes 3 doublings: the grid's {nx}x{ny} cells must be divisible by 8", key="grid")
        self.options = dict(variant="reference", center_head=center_head, checkpointing=checkpointing)
        self.image_stride = 16
        self.encoder = ref.Encoder(grid, pretrained=pretrained, checkpointing=checkpointing)
        self.decoder = ref.Decoder()
        self.to_logits = ref.to_logits(self.decoder.out_channels, 64, c + int(center_head))

    def convert_state_dict(self, state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """An official CVT Lightning checkpoint holds the network under ``backbone.``: strip it."""
        if self.variant == "reference" and state and any(k.startswith("backbone.") for k in state) and not any(k.startswith("encoder.") for k in state):
            return {k[len("backbone."):]: v for k, v in state.items() if not k.startswith(_NON_NETWORK)}
        return dict(state)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
        if self.variant == "reference":
            from vrkit.geometry.official import cvt_bev_to_vrkit

            z = self.to_logits(self.decoder(self.encoder(images, intrinsics, extrinsics)))
            return cvt_bev_to_vrkit(z[:, : self.grid.shape[0]])
        b, n, _, H, W = images.shape
        feats = self.backbone((images.reshape(b * n, 3, H, W) - self.mean) / self.std)
        centres = extrinsics[..., :3, 3] / self.position_scale
        x = self.bev_query.expand(b, -1, -1, -1)
        for layer, s in zip(self.layers, self.scales):
            f = feats[self.backbone.strides.index(s)]
            h, w = f.shape[-2:]
            rays = pixel_rays(intrinsics, extrinsics, (h, w), s)
            x = layer(x, self.bev_xy.to(f.dtype), f.reshape(b, n, -1, h, w), rays.to(f.dtype), centres.to(f.dtype))
        return self.head(self.decoder(x))
