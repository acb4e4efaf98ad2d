"""The lattice-mesh view synthesizers: ``worldsheet`` (a network predicts the mesh) and ``mesh``
(the mesh comes from ground-truth or lidar depth)."""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from vrkit.data import Frame
from vrkit.errors import ConfigError, DataError
from vrkit.interfaces import ViewSynthesizer
from vrkit.render.mesh import bounded_offsets, inverse_depth
from vrkit.rig import RigSpec
from vrkit_worldsheet.geometry import camera_models, ground_depth, relative_pose, render_lattice, sample_lattice
from vrkit_worldsheet.network import LatticePredictor, depth_logit

__all__ = ["LatticeMeshSynthesizer", "DepthMeshSynthesizer", "WorldsheetSynthesizer", "semantic_depth_masks"]

#: The built-in (procedural) world's semantic ids: 0 is no surface (sky), 9-12 are vehicles.
BUILTIN_SKY_IDS = (0,)
BUILTIN_VEHICLE_IDS = (9, 10, 11, 12)


def _opt(name: str, key: str) -> str:
    return f"synthesizers.{name}.options.{key}"


class LatticeMeshSynthesizer(ViewSynthesizer):
    """Shared part: a per-camera lattice (depth and offsets) rendered into each target camera.

    Subclasses implement :meth:`lattice`. The output's ``valid`` is the mesh's coverage; depth in
    the target view is the rendered mesh depth (0 where not covered); semantics and instances are
    dropped; boxes, ego pose and lidar points (all in the ego frame) pass through.
    """

    name = "mesh"

    def __init__(self, rows: int, cols: int, near: float, far: float, max_depth_ratio: float | None) -> None:
        if int(rows) < 2 or int(cols) < 2:
            raise ConfigError(f"expected a lattice of at least 2 x 2 vertices, got {rows} x {cols}", key=_opt(self.name, "rows"))
        if not 0 < float(near) < float(far):
            raise ConfigError(f"expected 0 < near < far metres, got near={near}, far={far}", key=_opt(self.name, "near"))
        if max_depth_ratio is not None and not float(max_depth_ratio) > 1:
            raise ConfigError(f"expected a ratio > 1 or null, got {max_depth_ratio}", key=_opt(self.name, "max_depth_ratio"))
        self.rows, self.cols = int(rows), int(cols)
        self.near, self.far = float(near), float(far)
        self.max_depth_ratio = None if max_depth_ratio is None else float(max_depth_ratio)

    def lattice(self, frame: Frame) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(depth [N, rows, cols], offsets [N, rows, cols, 2] or None)`` for the frame's cameras."""
        raise NotImplementedError

    def synthesize_frame(self, frame: Frame, target: RigSpec) -> Frame:
        images = frame.images
        depth, offsets = self.lattice(frame)
        sizes = {(c.height, c.width) for c in target.cameras}
        if len(sizes) != 1:
            raise ConfigError(f"target rig {target.name!r}: all cameras must share one image size, got {sorted(sizes)}")
        size = sizes.pop()
        poses = np.stack([relative_pose(np.eye(4), s, np.eye(4), t) for s, t in zip(frame.rig.cameras, target.cameras)])
        out = render_lattice(
            images, depth.to(images.dtype), None if offsets is None else offsets.to(images.dtype),
            camera_models(frame.rig), camera_models(target),
            torch.as_tensor(poses, dtype=torch.float64, device=images.device), size,
            texture_mask=frame.valid, max_depth_ratio=self.max_depth_ratio,
        )
        return frame.replace(
            images=out.image.detach().to(images.dtype).clamp(0, 1), rig=target, valid=out.mask,
            depth=out.depth.detach().to(torch.float32), lidar_depth=None, semantics=None, instances=None,
        )


class DepthMeshSynthesizer(LatticeMeshSynthesizer):
    """The lattice mesh built from known depth: an upper bound for mesh NVS and a renderer check.

    Args:
        rows, cols: lattice size; null (the default) gives a vertex every ``cell`` pixels of the
            frame's images (finer than the network's lattice: the depth is known everywhere).
        cell: vertex spacing in pixels when ``rows`` / ``cols`` are null.
        source: ``"depth"`` (the frame's dense depth), ``"lidar"`` (its sparse lidar depth, averaged
            over each vertex's cell) or ``"auto"`` (dense if present, else lidar).
        fallback: where a vertex has no depth (sky, no lidar return, a frame with neither):
            ``"far"`` puts it at ``far``; ``"ground"`` uses the ground plane (ego z = 0) where the
            ray meets it within ``far``, else ``far``; ``"error"`` refuses frames without depth.
        near, far: the depth range (metres); depths are clamped to it.
        max_depth_ratio: drop triangles stretched across depth edges (see
            :func:`vrkit.render.mesh.render_mesh`); null keeps the continuous sheet.
    """

    name = "mesh"

    def __init__(self, rows: int | None = None, cols: int | None = None, cell: int = 4, source: str = "auto",
                 fallback: str = "ground", near: float = 0.5, far: float = 200.0, max_depth_ratio: float | None = None) -> None:
        if int(cell) < 1:
            raise ConfigError(f"expected a positive cell size in pixels, got {cell}", key=_opt(self.name, "cell"))
        super().__init__(rows or 2, cols or 2, near, far, max_depth_ratio)
        self.fixed = (rows, cols)
        self.cell = int(cell)
        if source not in ("depth", "lidar", "auto"):
            raise ConfigError(f"expected depth, lidar or auto, got {source!r}", key=_opt(self.name, "source"))
        if fallback not in ("far", "ground", "error"):
            raise ConfigError(f"expected far, ground or error, got {fallback!r}", key=_opt(self.name, "fallback"))
        self.source, self.fallback = source, fallback

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {"cell": 8}

    def lattice(self, frame: Frame) -> tuple[torch.Tensor, None]:
        W, H = frame.image_size
        self.rows = self.fixed[0] or max(2, round(H / self.cell) + 1)
        self.cols = self.fixed[1] or max(2, round(W / self.cell) + 1)
        dense = frame.depth if self.source in ("depth", "auto") else None
        sparse = frame.lidar_depth if self.source == "lidar" or (self.source == "auto" and dense is None) else None
        n = len(frame.rig.cameras)
        dev = frame.images.device
        if dense is not None:
            depth = self._from_dense(dense.to(dev, torch.float32))
        elif sparse is not None:
            depth = self._from_sparse(sparse.to(dev, torch.float32))
        elif self.fallback == "error":
            raise DataError(f"frame {frame.token or '?'}: the mesh synthesizer needs depth or lidar_depth (source={self.source!r})")
        else:
            depth = torch.zeros(n, self.rows, self.cols, device=dev)
        if self.fallback == "ground":
            prior = torch.stack([ground_depth(c, self.rows, self.cols, self.far, device=dev) for c in frame.rig.cameras])
        else:
            prior = torch.full_like(depth, self.far)
        depth = torch.where(depth > 0, depth, prior).clamp(self.near, self.far)
        return depth, None

    def _from_dense(self, depth: torch.Tensor) -> torch.Tensor:
        """Vertex depths: bilinear in inverse depth on smooth surfaces, the nearest pixel at depth edges."""
        disp = torch.where(depth > 0, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth))
        nearest = sample_lattice(disp, self.rows, self.cols, "nearest")[:, 0]
        smooth = sample_lattice(disp, self.rows, self.cols, "bilinear")[:, 0]
        known = sample_lattice((depth > 0).float(), self.rows, self.cols, "bilinear")[:, 0] > 0.999
        use = known & ((smooth - nearest).abs() <= 0.1 * nearest)
        disp = torch.where(use, smooth, nearest)
        return torch.where(disp > 0, 1.0 / disp.clamp_min(1e-9), torch.zeros_like(disp))

    def _from_sparse(self, lidar: torch.Tensor) -> torch.Tensor:
        """Mean lidar depth in a cell-sized window around each vertex (0 where it has no return)."""
        H, W = lidar.shape[-2:]
        kh, kw = max(H // (self.rows - 1), 1) | 1, max(W // (self.cols - 1), 1) | 1
        hit = (lidar > 0).float()
        total = F.avg_pool2d(lidar * hit, (kh, kw), 1, (kh // 2, kw // 2), count_include_pad=False)
        count = F.avg_pool2d(hit, (kh, kw), 1, (kh // 2, kw // 2), count_include_pad=False)
        mean = total / count.clamp_min(1e-6)
        mean = torch.where(count > 0, mean, torch.zeros_like(mean))
        return sample_lattice(mean, self.rows, self.cols)[:, 0]


def semantic_depth_masks(frame: Frame, sky_ids: Sequence[int] = BUILTIN_SKY_IDS, vehicle_ids: Sequence[int] = BUILTIN_VEHICLE_IDS,
                         near_vehicle: float = 10.0) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Lidar-supervision masks from a frame's semantics: ``(sky, ignore)``, each ``[N, 1, H, W]`` bool or None.

    ``sky`` pixels are supervised at infinite depth; ``ignore`` marks vehicles nearer than
    ``near_vehicle`` metres (by the frame's dense depth when it has one, else every vehicle
    pixel), which the roof lidar cannot see. The paper gets these masks from a sky segmenter and
    Mask R-CNN; pass your own function as ``depth_masks`` to do the same on real data.
    """
    sem = frame.semantics
    if sem is None:
        return None, None
    sky = torch.isin(sem, torch.as_tensor(list(sky_ids), device=sem.device))
    vehicle = torch.isin(sem, torch.as_tensor(list(vehicle_ids), device=sem.device))
    if frame.depth is not None:
        vehicle &= (frame.depth > 0) & (frame.depth < near_vehicle)
    return sky, vehicle


class WorldsheetSynthesizer(LatticeMeshSynthesizer):
    """Worldsheet for driving scenes (the paper's Section 4): a network predicts the lattice mesh.

    For every source image a :class:`~vrkit_worldsheet.network.LatticePredictor` gives each of the
    ``rows x cols`` vertices a depth in ``(near, far)`` (inverse-depth parameterisation) and an
    in-plane offset of under half a cell; the mesh is rendered into the target camera with the
    differentiable lattice-mesh renderer. Training (:meth:`fit`, through Lightning) renders the
    meshes of frames n-1 and n+1 into frame n (paper Eq. 1-2).

    Args:
        rows, cols: lattice size (any, non-square images welcome).
        near, far: the depth range in metres.
        ssim: photometric loss 0.85 SSIM + 0.15 L1 (else L1 only).
        min_loss: per-pixel minimum over the two neighbours (else their mean).
        automask: Monodepth2's automasking (pixels the unwarped neighbour explains better are ignored).
        lidar: lidar depth supervision, direct and rendered (frames without lidar_depth skip it).
        prior: ``"none"`` or ``"ground"``: the depth logit is a residual over the ground-plane depth
            of each vertex (an extra of vrkit's, not the paper's; it speeds up short trainings).
        backbone, backbone_size, width: the predictor (see :func:`vrkit.nn.build_backbone`).
        lr, weight_decay, batch_size: AdamW and the loader (Worldsheet: 1e-4, 1e-5).
        max_steps: training steps (default 1000) unless the ``trainer`` given to :meth:`fit` sets
            its own ``max_steps``; None leaves the length to the Trainer's ``max_epochs``.
        offset_weight, smooth_weight, depth_weight: regularisers (offset L2 in cells, Laplacian of
            inverse depth) and the lidar loss weight.
        init_depth: the untrained network's depth (metres).
        max_depth_ratio: drop stretched triangles at inference (null: keep the sheet, as Worldsheet).
        depth_masks: ``frame -> (sky, ignore)`` for lidar supervision; default
            :func:`semantic_depth_masks` with the built-in world's class ids.
    """

    name = "worldsheet"
    requires_fit = True

    def __init__(
        self,
        rows: int = 17,
        cols: int = 33,
        near: float = 1.0,
        far: float = 100.0,
        ssim: bool = True,
        min_loss: bool = True,
        automask: bool = True,
        lidar: bool = True,
        prior: str = "none",
        backbone: str = "resnet",
        backbone_size: str = "small",
        width: int = 32,
        lr: float = 1e-3,
        weight_decay: float = 1e-5,
        batch_size: int = 4,
        max_steps: int | None = 1000,
        offset_weight: float = 0.025,
        smooth_weight: float = 0.001,
        depth_weight: float = 1.0,
        init_depth: float = 15.0,
        max_depth_ratio: float | None = None,
        depth_masks: Callable[[Frame], tuple] | None = None,
    ) -> None:
        super().__init__(rows, cols, near, far, max_depth_ratio)
        if prior not in ("none", "ground"):
            raise ConfigError(f"expected none or ground, got {prior!r}", key=_opt(self.name, "prior"))
        if max_steps is not None and int(max_steps) < 1:
            raise ConfigError(f"expected a positive number of steps, got {max_steps}", key=_opt(self.name, "max_steps"))
        if int(batch_size) < 1:
            raise ConfigError(f"expected a positive batch size, got {batch_size}", key=_opt(self.name, "batch_size"))
        self.config = {
            "rows": self.rows, "cols": self.cols, "near": self.near, "far": self.far, "prior": prior,
            "backbone": str(backbone), "backbone_size": str(backbone_size), "width": int(width),
        }
        self.switches = {"ssim": bool(ssim), "min_loss": bool(min_loss), "automask": bool(automask), "lidar": bool(lidar)}
        self.optim = {"lr": float(lr), "weight_decay": float(weight_decay), "batch_size": int(batch_size),
                      "max_steps": None if max_steps is None else int(max_steps)}
        self.weights = {"offset": float(offset_weight), "smooth": float(smooth_weight), "depth": float(depth_weight)}
        self.depth_masks = depth_masks or semantic_depth_masks
        init = depth_logit(float(init_depth), self.near, self.far) if prior == "none" else 0.0
        self.net = LatticePredictor(self.rows, self.cols, backbone, backbone_size, int(width), init_logit=init)
        self.net.eval()

    @classmethod
    def example_options(cls) -> dict[str, Any]:
        return {"rows": 5, "cols": 9, "width": 8, "batch_size": 2}

    # -- the mesh ---------------------------------------------------------------------------------

    def predict(self, images: torch.Tensor, cameras: Sequence) -> tuple[torch.Tensor, torch.Tensor]:
        """``(depth [B, rows, cols], offsets [B, rows, cols, 2])`` for ``images [B, 3, H, W]`` taken by ``cameras``.

        Differentiable (training calls it); ``cameras`` (one ``CameraSpec`` per image) matter only
        for the ground prior.
        """
        H, W = images.shape[-2:]
        logit, raw_offset = self.net(images)
        if self.config["prior"] == "ground":
            prior = torch.stack([ground_depth(c, self.rows, self.cols, self.far, images.dtype, images.device) for c in cameras])
            logit = logit + depth_logit(prior.clamp(self.near * 1.01, self.far * 0.99), self.near, self.far)
        depth = inverse_depth(logit, self.near, self.far)
        return depth, bounded_offsets(raw_offset, W, H)

    def lattice(self, frame: Frame) -> tuple[torch.Tensor, torch.Tensor]:
        images = frame.images
        self.net.to(images.device).eval()
        with torch.no_grad():
            return self.predict(images, frame.rig.cameras)

    # -- fitting and state ---------------------------------------------------------------------------

    def fit(self, frames: Sequence[Frame], *, trainer: Mapping[str, Any] | None = None) -> None:
        from vrkit_worldsheet.training import fit_worldsheet

        fit_worldsheet(self, frames, dict(trainer or {}))

    def state_dict(self) -> dict[str, Any]:
        return {"config": dict(self.config), "net": {k: v.detach().cpu() for k, v in self.net.state_dict().items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if set(state) != {"config", "net"}:
            raise ConfigError(f"worldsheet state must have keys config and net, got {sorted(state)}")
        if dict(state["config"]) != self.config:
            diff = sorted(k for k in self.config if state["config"].get(k) != self.config[k])
            raise ConfigError(f"worldsheet state was fitted with other options ({', '.join(diff)}): {dict(state['config'])}")
        self.net.load_state_dict(state["net"])
        self.net.eval()
