"""The published Lift-Splat-Shoot network, layer for layer, with the official checkpoints' key names.

Built from the facts of Philion & Fidler's code (``nv-tlabs/lift-splat-shoot``), not from a copy:

- ``camencode``: EfficientNet-B0 (efficientnet-pytorch, as ``camencode.trunk``); ``reduction_5``
  (320 channels, stride 32) upsampled x2 and concatenated after ``reduction_4`` (112, stride 16),
  an ``Up`` block to 512 channels, and a 1x1 ``depthnet`` to ``D + C`` channels: a softmax over
  the ``D`` depth bins times ``C`` context channels.
- the frustum: feature column ``c`` of ``fW`` stands for pixel ``u = c * (W - 1) / (fW - 1)``
  (``linspace(0, W - 1, fW)``), likewise rows, so the corner cells sit on the image corners
  rather than at pixel-block centres; depths ``arange(*dbound)``.
- the splat: a point goes to cell ``trunc((p - (bx - dx / 2)) / dx)``, truncated toward zero as
  the official ``.long()`` does, so points up to one cell *below* the grid's lower bound land in
  cell 0 (floor, vrkit's convention, would drop them). Sums use vrkit's cached pooling
  (:class:`~vrkit_lss.pooling.FrustumPooler`), not the cumsum trick; the cells are the same.
- ``bevencode``: a 7x7 stride-2 convolution, torchvision ResNet-18's ``bn1`` and ``layer1-3``, an
  ``Up`` x4 joining ``layer1``'s output, and x2 upsampling to the grid with a 3x3 and a 1x1 head.
- ``dx``, ``bx``, ``nx`` (the grid) and ``frustum`` are state, as in the official checkpoints.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError, DataError
from vrkit.nn.efficientnet import channels_last, efficientnet, efficientnet_stem, run_blocks
from vrkit.nn.resnet import init_resnet_, resnet_layer
from vrkit_lss.pooling import FrustumPooler

__all__ = ["Up", "CamEncode", "BevEncode", "reference_frustum", "reference_geometry", "reference_cells", "ReferencePooler", "grid_state"]


class Up(nn.Module):
    """Bilinear upsampling (corners aligned), concatenation after the skip, two 3x3 conv-BN-ReLUs."""

    def __init__(self, cin: int, cout: int, scale_factor: int = 2):
        super().__init__()
        self.scale_factor = scale_factor
        self.conv = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        )

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(coarse, scale_factor=self.scale_factor, mode="bilinear", align_corners=True)
        return self.conv(torch.cat([skip, up], dim=1))


class CamEncode(nn.Module):
    """Per-camera depth distribution and context: ``[B*N, 3, H, W] -> ([B*N, D, h, w], [B*N, C, h, w])``."""

    def __init__(self, depths: int, channels: int, pretrained=None):
        super().__init__()
        self.D, self.C = depths, channels
        self.trunk = efficientnet("efficientnet-b0", pretrained)
        self.up1 = Up(320 + 112, 512)
        self.depthnet = nn.Conv2d(512, depths + channels, 1)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The 512-channel stride-16 map: the trunk's last two reductions merged by ``up1``."""
        x = efficientnet_stem(self.trunk, channels_last(x))
        reductions = []
        for i in range(len(self.trunk._blocks)):
            y = run_blocks(self.trunk, x, i, i + 1)
            if y.shape[2] < x.shape[2]:  # a block that halves the height ends a reduction
                reductions.append(x)
            x = y
        reductions.append(x)
        return self.up1(reductions[4], reductions[3])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.depthnet(self.features(x))
        return y[:, : self.D].softmax(dim=1), y[:, self.D : self.D + self.C]


class BevEncode(nn.Module):
    """ResNet-18 layers 1-3 on the pooled BEV features, back up to the grid: ``[B, C, X, Y] -> [B, out, X, Y]``."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.layer1 = resnet_layer(64, 64, 2)
        self.layer2 = resnet_layer(64, 128, 2, stride=2)
        self.layer3 = resnet_layer(128, 256, 2, stride=2)
        # As the official code: torchvision's initialisation (zero-init residuals) for the trunk
        # parts, PyTorch's default for the new first convolution and the up-sampling heads.
        init_resnet_(nn.ModuleList([self.bn1, self.layer1, self.layer2, self.layer3]), zero_init_residual=True)
        self.up1 = Up(64 + 256, 256, scale_factor=4)
        self.up2 = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
            nn.Conv2d(256, 128, 3, padding=1, bias=False), nn.BatchNorm2d(128), nn.ReLU(inplace=True),
            nn.Conv2d(128, cout, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.bn1(self.conv1(x)))
        x1 = self.layer1(x)
        x = self.layer3(self.layer2(x1))
        return self.up2(self.up1(x, x1))


def grid_state(grid: BEVGrid, z_range: tuple[float, float]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The official ``dx, bx, nx`` of a vrkit grid: cell size, first cell centre and cell count per axis (x, y, z)."""
    bounds = [(grid.x[0], grid.x[1], grid.resolution), (grid.y[0], grid.y[1], grid.resolution), (z_range[0], z_range[1], z_range[1] - z_range[0])]
    dx = torch.tensor([b[2] for b in bounds], dtype=torch.float32)
    bx = torch.tensor([b[0] + b[2] / 2.0 for b in bounds], dtype=torch.float32)
    nx = torch.tensor([round((b[1] - b[0]) / b[2]) for b in bounds], dtype=torch.long)
    return dx, bx, nx


def reference_frustum(image_size: tuple[int, int], downsample: int, depths: torch.Tensor) -> torch.Tensor:
    """``[D, H / s, W / s, 3]`` float32 ``(u, v, d)`` of every feature cell and depth, as the official frustum."""
    W, H = image_size
    fH, fW = H // downsample, W // downsample
    d = depths.to(torch.float32).view(-1, 1, 1).expand(-1, fH, fW)
    D = d.shape[0]
    xs = torch.linspace(0, W - 1, fW, dtype=torch.float32).view(1, 1, fW).expand(D, fH, fW)
    ys = torch.linspace(0, H - 1, fH, dtype=torch.float32).view(1, fH, 1).expand(D, fH, fW)
    return torch.stack((xs, ys, d), -1)


def reference_geometry(frustum: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """Ego points ``[N, D, h, w, 3]`` of the frustum for cameras ``[N, 3, 3]``, ``[N, 4, 4]``.

    The official operations in their order and in float32 (``(u d, v d, d)``, then
    ``(R K^-1) p + t``), so cell boundaries fall where the official code puts them. vrkit's
    intrinsics already include any image augmentation, which LSS's ``post_rots`` would undo.
    """
    K = intrinsics.to(torch.float32)
    R, t = extrinsics[..., :3, :3].to(torch.float32), extrinsics[..., :3, 3].to(torch.float32)
    n = K.shape[0]
    p = frustum.unsqueeze(0).expand(n, *frustum.shape)
    p = torch.cat((p[..., :2] * p[..., 2:3], p[..., 2:3]), -1)
    combine = R.matmul(torch.inverse(K))
    points = combine.view(n, 1, 1, 1, 3, 3).matmul(p.unsqueeze(-1)).squeeze(-1)
    return points + t.view(n, 1, 1, 1, 3)


def reference_cells(points: torch.Tensor, dx: torch.Tensor, bx: torch.Tensor, nx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(point_index, cell_index)`` of ``points [P, 3]``: the official truncating assignment, sorted by cell.

    ``cell = trunc((p - (bx - dx / 2)) / dx)`` per axis; points with a cell outside ``[0, nx)``
    on any axis are dropped; ``cell_index = i * nx[1] + j`` (one height bin).
    """
    g = ((points - (bx - dx / 2.0)) / dx).long()
    kept = ((g >= 0) & (g < nx)).all(-1)
    point_index = torch.nonzero(kept).reshape(-1)
    cell = g[point_index, 0] * int(nx[1]) + g[point_index, 1]
    order = torch.argsort(cell, stable=True)
    return point_index[order], cell[order]


class ReferencePooler(FrustumPooler):
    """:class:`FrustumPooler` with the official frustum, float32 geometry and truncating cells."""

    def __init__(self, grid: BEVGrid, depths: torch.Tensor, downsample: int, z_range: tuple[float, float], method: str = "sparse"):
        super().__init__(grid, depths, downsample, z_range, method=method)
        self.dx, self.bx, self.nx = grid_state(grid, z_range)

    def assign(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        frustum = reference_frustum(image_size, self.stride, self.depths)
        points = reference_geometry(frustum, intrinsics, extrinsics).reshape(-1, 3)
        return reference_cells(points, self.dx, self.bx, self.nx)


def check_reference_config(grid: BEVGrid, z_range) -> None:
    """Refuse what the published architecture cannot do, with the field to change."""
    _, nx, ny = grid.shape
    if nx % 8 or ny % 8:
        raise ConfigError(f"the reference LSS BEV encoder needs a grid side divisible by 8, got {nx}x{ny} cells", key="grid")
    if not (len(z_range) == 2 and z_range[0] < z_range[1]):
        raise ConfigError(f"z_range must be [z_min, z_max] with z_min < z_max, got {list(z_range)}", key="model.options.z_range")


def check_grid_state(state: dict, prefix: str, own: dict[str, torch.Tensor]) -> None:
    """Refuse a checkpoint trained on another grid or depth range: its ``dx/bx/nx/frustum`` say so."""
    for name in ("dx", "bx", "nx"):
        theirs = state.get(prefix + name)
        if theirs is None or tuple(theirs.shape) != tuple(own[name].shape):
            continue  # key and shape mismatches are reported by the strict loader
        if not torch.allclose(theirs.double(), own[name].double(), atol=1e-5):
            raise DataError(
                f"checkpoint {name} = {[round(float(v), 4) for v in theirs]} but the recipe's grid gives "
                f"{[round(float(v), 4) for v in own[name]]} (dx: cell sizes, bx: first cell centres, nx: cells; "
                "set grid.x, grid.y, grid.resolution and model.options.z_range to the checkpoint's)"
            )
    theirs = state.get(prefix + "frustum")
    if theirs is not None and tuple(theirs.shape) == tuple(own["frustum"].shape):
        if not torch.allclose(theirs.double(), own["frustum"].double(), atol=1e-3):
            raise DataError("checkpoint frustum differs from the one of model.options.depth and image_size: "
                            "were the depth bins or the image size different?")
