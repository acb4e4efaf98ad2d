"""The published Cross-View Transformer (``cvt.yaml``), with the official checkpoints' key names.

Built from the facts of Zhou & Kraehenbuehl's code (``bradyz/cross_view_transformers``), not from a
copy. As the code builds it (its docstrings say otherwise):

- ``encoder.backbone.layers``: EfficientNet-B4 (efficientnet-pytorch) cut after block 10, in four
  groups: the stem, blocks 0-2, 3-6 and 7-10. The features are the outputs of groups 1 and 3,
  which the code calls ``reduction_2`` and ``reduction_4``: strides 4 and 16, 32 and 112
  channels (56 x 120 and 14 x 30 at 224 x 480).
- per scale, one cross-view attention and two ResNet bottlenecks on 128 x 25 x 25 BEV queries.
  The camera-aware embedding: a pixel's ray ``E^-1 [K^-1 (u, v, 1); 1]`` through a 1x1 conv
  (4 -> 128), minus the embedded camera centre ``E^-1[:, 3]``, L2-normalised (+1e-7); a query's
  ego position through a 1x1 conv (2 -> 128), minus the same camera embedding, normalised.
  Pixels are sampled at ``linspace(0, 1, w) * W`` (so the last column sits on ``u = W``) and query
  positions at ``linspace(0, 1, 25) * 200`` BEV pixels mapped through the view matrix.
  Keys: embedding + projected features; values: projected features; 4 heads x 32, a softmax over
  cameras x pixels jointly; the BEV input as skip; pre-LN MLP and post-LN.
- decoder: three x2 blocks [128, 128, 64], each adding a 1x1 projection of the 25 x 25 encoder
  output (nearest-upsampled); ``to_logits``: 3x3 conv-BN-ReLU and a 1x1 to the ``bev`` and
  ``center`` channels.
- the BEV image's rows run backward and its columns right; :class:`vrkit_cvt.CVTModel` flips it to
  vrkit's ``[C, X, Y]`` (:func:`vrkit.geometry.official.cvt_bev_to_vrkit`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vrkit.data.bev import BEVGrid
from vrkit.geometry.official import cvt_view_matrix
from vrkit.nn.efficientnet import channels_last, drop_connect_rate, efficientnet
from vrkit.nn.resnet import ResNetBottleneck

__all__ = ["TruncatedEfficientNet", "BEVEmbedding", "CrossAttention", "CrossViewAttention", "Encoder", "Decoder", "to_logits", "feature_grid"]

#: Block groups of EfficientNet-B4 up to ``reduction_4`` (the code's table), and the two picked.
_B4_GROUPS = ((0, 3), (3, 7), (7, 11))
_PICK = (1, 3)
FEATURE_CHANNELS = (32, 112)
FEATURE_STRIDES = (4, 16)


class _Blocks(nn.Sequential):
    """Consecutive MBConv blocks, each with its drop-connect rate (the library's, by global index)."""

    def __init__(self, net: nn.Module, start: int, stop: int):
        super().__init__(*[net._blocks[i] for i in range(start, stop)])
        self.rates = [drop_connect_rate(net, i) for i in range(start, stop)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block, rate in zip(self, self.rates):
            x = block(x, drop_connect_rate=rate)
        return x


#: Bytes the trunk keeps per input pixel for its backward pass (measured: 5.1 GB for 24 images of
#: 224 x 480), and the amount above which ``checkpointing="auto"`` recomputes instead.
_KEPT_BYTES_PER_PIXEL = 2000
_AUTO_CHECKPOINT_BYTES = 1 << 30


class TruncatedEfficientNet(nn.Module):
    """EfficientNet-B4 to block 10: ``[B, 3, H, W] -> [stride-4 (32 ch), stride-16 (112 ch)]``.

    ``checkpointing``: ``True`` recomputes each block group's activations in the backward pass
    (as the official code always does), ``False`` keeps them, ``"auto"`` recomputes when they
    would take more than 1 GB (more than about five 224 x 480 images).
    """

    def __init__(self, pretrained=None, checkpointing: bool | str = "auto"):
        super().__init__()
        net = efficientnet("efficientnet-b4", pretrained)
        groups = [nn.Sequential(net._conv_stem, net._bn0, net._swish)] + [_Blocks(net, a, b) for a, b in _B4_GROUPS]
        self.layers = nn.Sequential(*groups)
        self.checkpointing = checkpointing

    def recomputes(self, x: torch.Tensor) -> bool:
        """Whether a training forward pass on ``x`` recomputes its activations in the backward pass."""
        if not (self.training and torch.is_grad_enabled()) or self.checkpointing is False:
            return False
        return self.checkpointing is True or x.shape[0] * x.shape[2] * x.shape[3] * _KEPT_BYTES_PER_PIXEL > _AUTO_CHECKPOINT_BYTES

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = channels_last(x)
        recompute = self.recomputes(x)
        out = []
        for layer in self.layers:
            if recompute:
                x = torch.utils.checkpoint.checkpoint(layer, x, use_reentrant=False)
            else:
                x = layer(x)
            out.append(x)
        return [out[i] for i in _PICK]


def feature_grid(height: int, width: int, scale_x: float, scale_y: float) -> torch.Tensor:
    """``[3, h, w]``: ``(x, y, 1)`` at ``linspace(0, 1) * scale`` over the columns (x) and rows (y), float32."""
    xs = torch.linspace(0, 1, width) * scale_x
    ys = torch.linspace(0, 1, height) * scale_y
    grid = torch.stack(torch.meshgrid((xs, ys), indexing="xy"), 0)
    return torch.cat([grid, torch.ones(1, height, width)], 0)


class BEVEmbedding(nn.Module):
    """The learned 128 x h x w BEV queries and the ego positions they stand for (``grid [3, h, w]``)."""

    def __init__(self, dim: int, grid: BEVGrid, upsamples: int, sigma: float = 1.0):
        super().__init__()
        _, rows, cols = grid.shape  # CVT's BEV image: rows along ego x, columns along ego y
        h, w = rows // 2**upsamples, cols // 2**upsamples
        pixels = feature_grid(h, w, float(cols), float(rows))
        V_inv = torch.tensor(cvt_view_matrix(grid), dtype=torch.float32).inverse()
        self.register_buffer("grid", (V_inv @ pixels.reshape(3, -1)).reshape(3, h, w), persistent=False)
        self.learned_features = nn.Parameter(sigma * torch.randn(dim, h, w))


class CrossAttention(nn.Module):
    """Multi-head attention of per-camera queries over all cameras' keys, then LN, MLP, LN."""

    def __init__(self, dim: int, heads: int, dim_head: int, qkv_bias: bool = True):
        super().__init__()
        self.scale = dim_head**-0.5
        self.heads, self.dim_head = heads, dim_head
        self.to_q = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, heads * dim_head, bias=qkv_bias))
        self.to_k = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, heads * dim_head, bias=qkv_bias))
        self.to_v = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, heads * dim_head, bias=qkv_bias))
        self.proj = nn.Linear(heads * dim_head, dim)
        self.prenorm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.postnorm = nn.LayerNorm(dim)

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, skip: torch.Tensor | None) -> torch.Tensor:
        """``q [B, N, d, H, W]``, ``k, v [B, N, d, h, w]``, ``skip [B, d, H, W]`` -> ``[B, d, H, W]``."""
        b, n, d, H, W = q.shape
        m, dh = self.heads, self.dim_head
        q = self.to_q(q.flatten(3).transpose(-1, -2))  # [B, N, Q, m*dh]
        k = self.to_k(k.flatten(3).transpose(-1, -2))  # [B, N, K, m*dh]
        v = self.to_v(v.flatten(3).transpose(-1, -2))
        q = q.unflatten(-1, (m, dh)).permute(0, 3, 1, 2, 4)  # [B, m, N, Q, dh]
        k = k.unflatten(-1, (m, dh)).permute(0, 3, 1, 2, 4)
        v = v.unflatten(-1, (m, dh)).permute(0, 3, 1, 2, 4)
        a = joint_camera_attention(q * self.scale, k, v)  # [B, m, Q, dh]
        z = self.proj(a.permute(0, 2, 1, 3).flatten(2))  # [B, Q, d]
        if skip is not None:
            z = z + skip.flatten(2).transpose(1, 2)
        z = self.prenorm(z)
        z = z + self.mlp(z)
        z = self.postnorm(z)
        return z.transpose(1, 2).reshape(b, d, H, W)


def joint_camera_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, block_bytes: int = 1 << 23) -> torch.Tensor:
    """Softmax attention whose query differs per camera, normalised over cameras x keys jointly.

    ``q [B, m, N, Q, dh]`` (already scaled), ``k, v [B, m, N, K, dh]`` -> ``[B, m, Q, dh]``:
    ``out[q] = sum_{n,k} softmax_{n,k}(q_n . k_{n,k}) v_{n,k}``.

    The logits of all queries at once are ``B x m x N x Q x K`` floats (1.6 GB at CVT's 224 x 480,
    batch 4, six cameras), and a plain softmax writes and re-reads several tensors of that size,
    at memory speed, and keeps them for the backward pass. This works through one (sample, head)
    and a few queries at a time, a block of about ``block_bytes`` of logits that stays in the
    cache, and keeps only each query's log-sum-exp; the backward pass recomputes a block's
    logits (as flash attention does). Equal to the plain computation up to float rounding.
    """
    return _JointCameraAttention.apply(q, k, v, block_bytes)


def _rows_per_block(q: torch.Tensor, k: torch.Tensor, block_bytes: int) -> int:
    n, K = k.shape[2], k.shape[3]
    return max(1, min(q.shape[3], block_bytes // max(1, n * K * q.element_size())))


class _JointCameraAttention(torch.autograd.Function):
    # Under CUDA autocast the blocks run in float32: a half-precision sum over 40k keys loses the
    # normaliser's precision.
    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, block_bytes: int) -> torch.Tensor:
        B, m, n, Q, _ = q.shape
        rows = _rows_per_block(q, k, block_bytes)
        qf, kf, vf = q.reshape(B * m, n, Q, -1), k.reshape(B * m, n, k.shape[3], -1), v.reshape(B * m, n, v.shape[3], -1)
        out = q.new_empty(B * m, Q, v.shape[-1])
        lse = q.new_empty(B * m, Q)
        for i in range(B * m):
            kt, vi = kf[i].transpose(-1, -2), vf[i]
            for a in range(0, Q, rows):
                s = torch.matmul(qf[i, :, a : a + rows], kt)  # [N, rows, K]
                top = s.amax(dim=(0, 2))  # [rows]
                p = s.sub_(top[None, :, None]).exp_()
                total = p.sum(dim=(0, 2))
                out[i, a : a + rows] = torch.matmul(p, vi).sum(0).div_(total[:, None])
                lse[i, a : a + rows] = top + total.log()
        ctx.save_for_backward(q, k, v, out, lse)
        ctx.rows = rows
        return out.reshape(B, m, Q, -1)

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx, grad: torch.Tensor):
        q, k, v, out, lse = ctx.saved_tensors
        B, m, n, Q, _ = q.shape
        rows = ctx.rows
        qf, kf, vf = q.reshape(B * m, n, Q, -1), k.reshape(B * m, n, k.shape[3], -1), v.reshape(B * m, n, v.shape[3], -1)
        g = grad.reshape(B * m, Q, -1).contiguous()
        delta = (g * out).sum(-1)  # [B*m, Q]: sum over keys of p * dp, per query
        dq, dk, dv = torch.empty_like(qf), torch.zeros_like(kf), torch.zeros_like(vf)
        for i in range(B * m):
            ki, vt = kf[i], vf[i].transpose(-1, -2)
            for a in range(0, Q, rows):
                qc, gc = qf[i, :, a : a + rows], g[i, a : a + rows]  # [N, rows, dh], [rows, dh]
                p = torch.matmul(qc, ki.transpose(-1, -2)).sub_(lse[i, None, a : a + rows, None]).exp_()  # [N, rows, K]
                dv[i] += torch.matmul(p.transpose(-1, -2), gc)
                ds = torch.matmul(gc, vt).sub_(delta[i, None, a : a + rows, None]).mul_(p)
                dq[i, :, a : a + rows] = torch.matmul(ds, ki)
                dk[i] += torch.matmul(ds.transpose(-1, -2), qc)
        return dq.reshape(q.shape), dk.reshape(k.shape), dv.reshape(v.shape), None


class CrossViewAttention(nn.Module):
    """One scale's camera-aware cross-view attention (``cross_views.i`` in the checkpoints)."""

    def __init__(self, feat_dim: int, dim: int, heads: int = 4, dim_head: int = 32, qkv_bias: bool = True):
        super().__init__()
        self.feature_linear = nn.Sequential(nn.BatchNorm2d(feat_dim), nn.ReLU(), nn.Conv2d(feat_dim, dim, 1, bias=False))
        self.feature_proj = nn.Sequential(nn.BatchNorm2d(feat_dim), nn.ReLU(), nn.Conv2d(feat_dim, dim, 1, bias=False))
        self.bev_embed = nn.Conv2d(2, dim, 1)
        self.img_embed = nn.Conv2d(4, dim, 1, bias=False)
        self.cam_embed = nn.Conv2d(4, dim, 1, bias=False)
        self.cross_attend = CrossAttention(dim, heads, dim_head, qkv_bias)

    def forward(self, x: torch.Tensor, bev: BEVEmbedding, feature: torch.Tensor, I_inv: torch.Tensor, E_inv: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """``x [B, d, H, W]``, ``feature [B, N, c, h, w]``, ``I_inv [B, N, 3, 3]``, ``E_inv`` (camera to ego) ``[B, N, 4, 4]``."""
        b, n, _, h, w = feature.shape
        W_img, H_img = image_size
        pixel = feature_grid(h, w, float(W_img), float(H_img)).to(feature).reshape(3, -1)  # [3, h*w]
        c_embed = self.cam_embed(E_inv[..., -1:].flatten(0, 1)[..., None])  # [B*N, d, 1, 1]
        cam = F.pad(I_inv @ pixel, (0, 0, 0, 1), value=1)  # [B, N, 4, h*w]
        d_embed = self.img_embed((E_inv @ cam).flatten(0, 1).reshape(b * n, 4, h, w))
        img_embed = d_embed - c_embed
        img_embed = img_embed / (img_embed.norm(dim=1, keepdim=True) + 1e-7)
        bev_embed = self.bev_embed(bev.grid[:2][None]) - c_embed  # [B*N, d, H, W]
        bev_embed = bev_embed / (bev_embed.norm(dim=1, keepdim=True) + 1e-7)
        query = bev_embed.unflatten(0, (b, n)) + x[:, None]
        flat = feature.flatten(0, 1)
        key = (img_embed + self.feature_proj(flat)).unflatten(0, (b, n))
        value = self.feature_linear(flat).unflatten(0, (b, n))
        return self.cross_attend(query, key, value, skip=x)


class Encoder(nn.Module):
    """Trunk, BEV queries, and per scale a cross-view attention and two bottlenecks: ``-> [B, 128, h, w]``."""

    def __init__(self, grid: BEVGrid, dim: int = 128, upsamples: int = 3, pretrained=None, checkpointing: bool | str = "auto"):
        super().__init__()
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)
        self.backbone = TruncatedEfficientNet(pretrained, checkpointing)
        self.bev_embedding = BEVEmbedding(dim, grid, upsamples)
        self.cross_views = nn.ModuleList(CrossViewAttention(c, dim) for c in FEATURE_CHANNELS)
        self.layers = nn.ModuleList(nn.Sequential(ResNetBottleneck(dim, dim // 4), ResNetBottleneck(dim, dim // 4)) for _ in FEATURE_CHANNELS)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, sensor_to_ego: torch.Tensor) -> torch.Tensor:
        b, n, _, H, W = images.shape
        I_inv = intrinsics.inverse()
        features = self.backbone((images.flatten(0, 1) - self.mean) / self.std)
        x = self.bev_embedding.learned_features.expand(b, -1, -1, -1)
        for cross_view, feature, layer in zip(self.cross_views, features, self.layers):
            x = cross_view(x, self.bev_embedding, feature.unflatten(0, (b, n)), I_inv, sensor_to_ego, (W, H))
            x = layer(x)
        return x


class _DecoderBlock(nn.Module):
    def __init__(self, cin: int, cout: int, skip_dim: int, factor: int = 2):
        super().__init__()
        mid = cout // factor
        self.conv = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
            nn.Conv2d(cin, mid, 3, padding=1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, cout, 1, bias=False), nn.BatchNorm2d(cout),
        )
        self.up = nn.Conv2d(skip_dim, cout, 1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        return self.relu(x + F.interpolate(self.up(skip), x.shape[-2:]))


class Decoder(nn.Module):
    """x2 upsampling blocks, each with a residual from the encoder's output."""

    def __init__(self, dim: int = 128, blocks: tuple[int, ...] = (128, 128, 64)):
        super().__init__()
        widths = (dim, *blocks)
        self.layers = nn.Sequential(*[_DecoderBlock(widths[i], widths[i + 1], dim) for i in range(len(blocks))])
        self.out_channels = widths[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x
        for layer in self.layers:
            y = layer(y, x)
        return y


def to_logits(cin: int, dim_last: int, outputs: int) -> nn.Sequential:
    """The head: 3x3 conv-BN-ReLU and a 1x1 convolution to every output channel."""
    return nn.Sequential(
        nn.Conv2d(cin, dim_last, 3, padding=1, bias=False), nn.BatchNorm2d(dim_last), nn.ReLU(inplace=True),
        nn.Conv2d(dim_last, outputs, 1),
    )
