"""Cross-View Transformers (Zhou and Kraehenbuehl, CVPR 2022) as a vrkit BEV model."""

from __future__ import annotations

from typing import Any, Sequence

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


class CVTModel(BEVModel):
    """Cross-view attention from a coarse grid of learned BEV queries, then a convolutional decoder.

    Args:
        grid: the BEV grid (and classes) to predict; X and Y divisible by ``2 ** upsamples``.
        backbone, backbone_size, backbone_weights: the image encoder (see :mod:`vrkit.nn`).
        scales: the backbone strides attended to, one cross-view attention layer each
            (CVT: 8 and 32 at 224x480; the small default uses 8 and 16).
        dim, heads, dim_head: width of the BEV queries and of the attention (CVT: 128, 4, 32).
        upsamples: decoder doublings from the query grid to the BEV grid (CVT: 3, 25 -> 200).

    Shapes:
        ``images [B, N, 3, H, W]``, ``intrinsics [B, N, 3, 3]``, ``extrinsics [B, N, 4, 4]``
        -> logits ``[B, C, X, Y]``. H and W are multiples of ``max(scales)``.
    """

    image_stride = 16

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {"scales": (8, 16), "dim": 16, "heads": 2, "dim_head": 8, "upsamples": 2}

    @classmethod
    def paper_options(cls) -> dict[str, Any]:
        """Options close to the CVT paper's (for GPUs; 224x480 images)."""
        return {"backbone": "efficientnet", "backbone_size": "b0", "scales": (8, 32), "dim": 128, "heads": 4, "dim_head": 32, "upsamples": 3}

    def __init__(
        self,
        grid: BEVGrid,
        backbone: str = "efficientnet",
        backbone_size: str = "small",
        backbone_weights: str | None = None,
        scales: Sequence[int] = (8, 16),
        dim: int = 64,
        heads: int = 4,
        dim_head: int = 16,
        upsamples: int = 2,
    ):
        super().__init__(grid)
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

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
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
