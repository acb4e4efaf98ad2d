"""Training Worldsheet on temporal sequences (the paper's Eq. 1-2), as a LightningModule."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from vrkit.data import Frame
from vrkit.errors import DataError
from vrkit.training import per_rank_batch
from vrkit_worldsheet.geometry import camera_models, relative_pose, render_lattice
from vrkit_worldsheet.losses import combine_errors, masked_mean, photometric_error

__all__ = ["SequenceTriplets", "WorldsheetModule", "fit_worldsheet"]


class SequenceTriplets(Dataset):
    """Frame n with its neighbours n-1 and n+1 (or one neighbour twice at a sequence's end).

    Each item is a dict of tensors: ``target [N, 3, H, W]``, ``sources [2, N, 3, H, W]``,
    ``source_to_target [2, N, 4, 4]`` (float64), ``lidar_*`` depth (0 for none), ``sky_*`` and
    ``ignore_*`` masks, and ``rig`` (an index into :attr:`rigs`). Frames are read once and kept.
    """

    def __init__(self, frames: Sequence[Frame], depth_masks) -> None:
        self.frames, self.depth_masks = frames, depth_masks
        self.items: list[tuple[int, int, int]] = []
        for n in range(len(frames)):
            nb = frames[n].neighbours
            prev, nxt = nb.get(-1, nb.get(1)), nb.get(1, nb.get(-1))
            if prev is not None:
                self.items.append((n, int(prev), int(nxt)))
        if not self.items:
            raise DataError(f"worldsheet: none of the {len(frames)} training frames has a temporal neighbour (Frame.neighbours)")
        self.rigs: list = []
        self._memo: dict[int, dict[str, Any]] = {}

    def __len__(self) -> int:
        return len(self.items)

    def _load(self, k: int) -> dict[str, Any]:
        if k not in self._memo:
            f = self.frames[k]
            sky, ignore = self.depth_masks(f)
            shape = (f.images.shape[0], 1) + tuple(f.images.shape[-2:])
            none = torch.zeros(shape, dtype=torch.bool)
            self._memo[k] = {
                "frame": f,
                "lidar": f.lidar_depth.float() if f.lidar_depth is not None else torch.zeros(shape),
                "sky": sky.bool() if sky is not None else none,
                "ignore": ignore.bool() if ignore is not None else none,
            }
        return self._memo[k]

    def _rig_index(self, rig) -> int:
        for i, r in enumerate(self.rigs):
            if r == rig:
                return i
        self.rigs.append(rig)
        return len(self.rigs) - 1

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        n, p, q = self.items[i]
        t, srcs = self._load(n), [self._load(p), self._load(q)]
        ft = t["frame"]
        poses = [[relative_pose(s["frame"].ego_pose, cs, ft.ego_pose, ct) for cs, ct in zip(s["frame"].rig.cameras, ft.rig.cameras)] for s in srcs]
        return {
            "target": ft.images.float(),
            "sources": torch.stack([s["frame"].images.float() for s in srcs]),
            "source_to_target": torch.as_tensor(np.asarray(poses), dtype=torch.float64),
            "lidar_t": t["lidar"], "lidar_s": torch.stack([s["lidar"] for s in srcs]),
            "sky_t": t["sky"], "sky_s": torch.stack([s["sky"] for s in srcs]),
            "ignore_t": t["ignore"], "ignore_s": torch.stack([s["ignore"] for s in srcs]),
            "has_lidar": torch.tensor(ft.lidar_depth is not None),
            "rig": torch.tensor(self._rig_index(ft.rig)),
        }


class WorldsheetModule(L.LightningModule):
    """The research code: one step renders frames n-1 and n+1 into frame n and scores them.

    Losses (each switch in ``synth.switches``):
        - photometric: L1, or 0.85 SSIM + 0.15 L1 (``ssim``), combined over the two neighbours by
          per-pixel minimum (``min_loss``) or mean, over pixels some render covers, with
          automasking (``automask``): pixels where an unwarped neighbour matches frame n better
          than any render are ignored (static scenes, things moving with the car).
        - lidar (``lidar``): L1 in inverse depth (x ``near``, so 1 is a depth of ``near``) between
          the mesh's depth in its own view and that frame's lidar (direct), and between the
          rendered depth in frame n and frame n's lidar (rendered, minimum over neighbours with
          ``min_loss``); sky pixels are supervised at infinite depth, ``ignore`` pixels skipped.
        - regularisers: offsets' L2 (in cells) and the Laplacian of the inverse-depth lattice.
    """

    def __init__(self, synth, rigs: list) -> None:
        super().__init__()
        self.synth = synth
        self.net = synth.net
        self.rigs = rigs

    def configure_optimizers(self):
        o = self.synth.optim
        return torch.optim.AdamW(self.net.parameters(), lr=o["lr"], weight_decay=o["weight_decay"])

    def training_step(self, batch: Mapping[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        losses = self.losses(batch)
        self.log_dict({f"train/{k}": v.detach() for k, v in losses.items()}, prog_bar=True, batch_size=batch["target"].shape[0])
        return losses["loss"]

    def losses(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        s = self.synth
        sw, wt = s.switches, s.weights
        target, sources = batch["target"], batch["sources"]
        B, S, N, C, H, W = sources.shape
        rigs = [self.rigs[int(r)] for r in batch["rig"]]
        cams = [c for rig in rigs for _ in range(S) for c in rig.cameras]  # order (b, s, k)
        models = [c.model for c in cams]
        src = sources.reshape(B * S * N, C, H, W)
        depth, offsets = s.predict(src, cams)
        rendered = render_lattice(src, depth, offsets, models, models, batch["source_to_target"].reshape(-1, 4, 4), (H, W))
        tgt = target[:, None].expand(B, S, N, C, H, W).reshape(-1, C, H, W)

        def per_source(x):  # [B*S*N, 1, H, W] -> [B*N, S, H, W]
            return x.reshape(B, S, N, H, W).transpose(1, 2).reshape(B * N, S, H, W)

        err = per_source(photometric_error(rendered.image, tgt, sw["ssim"]))
        cover = per_source(rendered.mask)
        err, valid = combine_errors(err, cover, sw["min_loss"])
        out: dict[str, torch.Tensor] = {}
        if sw["automask"]:
            ident = per_source(photometric_error(src, tgt, sw["ssim"]))
            ident = ident + torch.randn_like(ident) * 1e-5  # Monodepth2: breaks ties on flat regions
            valid = valid & (err < ident.amin(1))
        out["photo"] = masked_mean(err, valid)
        loss = out["photo"]

        if sw["lidar"] and bool(batch["has_lidar"].any()):
            near = s.near
            inv = lambda d: torch.where(d > 0, near / d.clamp_min(1e-6), torch.zeros_like(d))
            # Direct: the mesh's depth in its own view against that frame's lidar.
            ident_T = torch.eye(4, dtype=torch.float64, device=src.device).expand(B * S * N, 4, 4)
            own = render_lattice(src, depth, offsets, models, models, ident_T, (H, W))
            lid_s = batch["lidar_s"].reshape(-1, 1, H, W)
            sky_s, ign_s = batch["sky_s"].reshape(-1, 1, H, W), batch["ignore_s"].reshape(-1, 1, H, W)
            sup = ((lid_s > 0) | sky_s) & ~ign_s & own.mask
            direct = (inv(own.depth) - torch.where(sky_s, torch.zeros_like(lid_s), inv(lid_s))).abs()
            out["depth_direct"] = masked_mean(direct, sup)
            # Rendered: the neighbours' meshes in frame n against frame n's lidar.
            lid_t = batch["lidar_t"][:, None].expand(B, S, N, 1, H, W).reshape(-1, 1, H, W)
            sky_t = batch["sky_t"][:, None].expand(B, S, N, 1, H, W).reshape(-1, 1, H, W)
            ign_t = batch["ignore_t"][:, None].expand(B, S, N, 1, H, W).reshape(-1, 1, H, W)
            r_err = (inv(rendered.depth) - torch.where(sky_t, torch.zeros_like(lid_t), inv(lid_t))).abs()
            r_ok = per_source(((lid_t > 0) | sky_t) & ~ign_t & rendered.mask)
            r_err, r_valid = combine_errors(per_source(r_err), r_ok, sw["min_loss"])
            out["depth_rendered"] = masked_mean(r_err, r_valid)
            loss = loss + wt["depth"] * (out["depth_direct"] + out["depth_rendered"])

        cell = depth.new_tensor([W / (s.cols - 1), H / (s.rows - 1)])
        out["offset"] = ((offsets / cell) ** 2).mean()
        disp = s.near / depth
        lap = 4 * disp[:, 1:-1, 1:-1] - disp[:, :-2, 1:-1] - disp[:, 2:, 1:-1] - disp[:, 1:-1, :-2] - disp[:, 1:-1, 2:]
        out["smooth"] = lap.abs().mean() if lap.numel() else disp.new_zeros(())
        out["loss"] = loss + wt["offset"] * out["offset"] + wt["smooth"] * out["smooth"]
        return out


def _collate(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def fit_worldsheet(synth, frames: Sequence[Frame], trainer: dict[str, Any]) -> None:
    """Train ``synth.net`` on ``frames`` with ``lightning.Trainer(**trainer)``; the net ends on the CPU in eval mode."""
    data = SequenceTriplets(frames, synth.depth_masks)
    for i in range(len(data)):  # register the rigs before the module is built
        data._rig_index(data.frames[data.items[i][0]].rig)
    # The option is the global batch: under DDP each process loads its share.
    batch = per_rank_batch(synth.optim["batch_size"], trainer, key="worldsheet option batch_size")
    loader = DataLoader(data, batch_size=min(batch, len(data)), shuffle=True, collate_fn=_collate, num_workers=0)
    kwargs = {"logger": False, "enable_checkpointing": False, "enable_model_summary": False, "gradient_clip_val": 5.0, **trainer}
    # A trainer that sets its own length (the conformance kit's few steps) wins over the option.
    if synth.optim["max_steps"] is not None and "max_steps" not in trainer:
        kwargs.update(max_steps=synth.optim["max_steps"], max_epochs=-1)
    module = WorldsheetModule(synth, data.rigs)
    synth.net.train()
    L.Trainer(**kwargs).fit(module, train_dataloaders=loader)
    synth.net.cpu().eval()
