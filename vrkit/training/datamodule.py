"""From frames to batches: ``BEVFrameDataset`` and the ``BEVDataModule`` around it.

A batch is a dict::

    images      [B, N, 3, H, W]  float32 in [0, 1]
    intrinsics  [B, N, 3, 3]     of the (augmented) images
    extrinsics  [B, N, 4, 4]     sensor_to_ego (mirrored for flipped samples, rotated under
                                 extrinsic augmentation, the calibration rig's under source*)
    bev         [B, C, X, Y]     labels rasterised from the (transformed) boxes
    visibility  [B, C, X, Y]     per cell, the largest visibility of the boxes covering it (0 off boxes)

Any sequence of :class:`~vrkit.data.Frame` works: an adapter's ``frames(split, rig)``, a list of
synthesized frames, or both concatenated.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import lightning as L
import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from vrkit.data.bev import BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.data.labels import LabelDefinition
from vrkit.errors import ConfigError, DataError, RigError
from vrkit.interfaces import DatasetAdapter
from vrkit.training.augment import (
    MIRROR_CAMERA,
    MIRROR_EGO,
    ExtrinsicAugmentation,
    ImageAugmentation,
    flip_matrix,
    mirror_boxes,
    resize_crop_matrix,
    warp_images,
)

__all__ = ["BEVFrameDataset", "BEVDataModule", "visibility_map", "labels_and_visibility", "frame_calibration"]

_EVERY_BOX = LabelDefinition()


def labels_and_visibility(grid: BEVGrid, boxes: Boxes3D) -> tuple[torch.Tensor, torch.Tensor]:
    """``(grid.rasterize(boxes), visibility_map(grid, boxes))`` in one rasterisation.

    A cell's largest ``1 + visibility`` is 0 off every box and ``1 + v`` on boxes whose most
    visible one has visibility ``v``, so both maps come from one pass.
    """
    return _EVERY_BOX.labels_and_visibility(grid, boxes)


def visibility_map(grid: BEVGrid, boxes: Boxes3D) -> torch.Tensor:
    """``[C, X, Y]``: for each cell the largest ``visibility`` of the boxes covering it, 0 elsewhere."""
    return grid.rasterize(boxes, values=boxes.visibility)


def frame_calibration(frame: Frame, rig=None) -> tuple[np.ndarray, np.ndarray]:
    """``(K [N, 3, 3], E [N, 4, 4])`` float64 of ``rig`` (default the frame's), scaled to the frame's images.

    Raises:
        DataError: a camera has no pinhole intrinsics (f-theta frames must be rectified first),
            or ``rig``'s cameras do not match the frame's.
    """
    rig = rig or frame.rig
    where = f"frame {frame.token or frame.scene or '?'}"
    if len(rig.cameras) != len(frame.rig.cameras):
        raise DataError(f"{where}: calibration rig {rig.name!r} has {len(rig.cameras)} cameras, the frame has {len(frame.rig.cameras)}")
    w, h = frame.image_size
    Ks, Es = [], []
    for cam in rig.cameras:
        try:
            K = cam.intrinsics
        except RigError as err:
            raise DataError(f"{where}: {err}") from None
        # A calibration rig of another image size is rescaled to the frame's images.
        Ks.append(resize_crop_matrix((w / cam.width, h / cam.height)) @ K)
        Es.append(np.asarray(cam.sensor_to_ego, dtype=np.float64))
    return np.stack(Ks), np.stack(Es)


class BEVFrameDataset(Dataset):
    """Training samples from a sequence of frames, with optional augmentation.

    Args:
        frames: any sequence of :class:`Frame` (lazy sequences are read one frame at a time).
        grid: the BEV grid labels are rasterised on.
        image_size: ``(W, H)`` of the model's input; default: the frames' own size.
        augment: image augmentation (training only), or None.
        extrinsic_augment: rotation of rig and boxes together (training only), or None.
        calibration_rig: a rig whose calibration replaces the frames' own (the *source\\**
            baseline: target-rig images with the source rig's intrinsics and extrinsics).
        seed: base seed of the augmentations; each draw also uses torch's RNG (seeded per
            DataLoader worker), so epochs and workers differ but a seeded run repeats.
        labels: the data's label definition (which boxes are labelled, how they fill cells);
            default every box by cell centres.
    """

    def __init__(
        self,
        frames: Sequence[Frame],
        grid: BEVGrid,
        image_size: tuple[int, int] | None = None,
        augment: ImageAugmentation | None = None,
        extrinsic_augment: ExtrinsicAugmentation | None = None,
        calibration_rig=None,
        seed: int = 0,
        labels: LabelDefinition | None = None,
    ):
        self.frames, self.grid, self.labels = frames, grid, labels
        self.image_size = tuple(image_size) if image_size is not None else None
        self.augment, self.extrinsic_augment = augment, extrinsic_augment
        self.calibration_rig, self.seed = calibration_rig, seed

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        frame = self.frames[index]
        if not isinstance(frame, Frame):
            raise DataError(f"item {index}: expected a vrkit.data.Frame, got {type(frame).__name__}")
        random = self.augment is not None or self.extrinsic_augment is not None
        rng = np.random.default_rng([self.seed, index, int(torch.randint(0, 2**62, ()))]) if random else None
        return self.transform(frame, rng)

    def transform(self, frame: Frame, rng: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        """The sample of one frame; ``rng`` drives the augmentations (None: deterministic)."""
        K, E = frame_calibration(frame, self.calibration_rig)
        boxes = frame.boxes
        in_size = frame.image_size
        out_size = self.image_size or in_size
        n = len(K)
        if rng is not None and self.augment is not None:
            A = [self.augment.sample(rng, in_size, out_size) for _ in range(n)]
            flip = self.augment.sample_flip(rng)
        else:
            A = [resize_crop_matrix((out_size[0] / in_size[0], out_size[1] / in_size[1]))] * n
            flip = False
        if rng is not None and self.extrinsic_augment is not None:
            G = self.extrinsic_augment.sample(rng, E)
            E = G[None] @ E
            boxes = boxes.transform(G)
        if flip:
            Fl = flip_matrix(out_size[0])
            A = [Fl @ a for a in A]
            K = np.stack([a @ k @ MIRROR_CAMERA[:3, :3] for a, k in zip(A, K)])
            E = MIRROR_EGO[None] @ E @ MIRROR_CAMERA[None]
            boxes = mirror_boxes(boxes)
        else:
            K = np.stack([a @ k for a, k in zip(A, K)])
        identity = out_size == in_size and all(np.allclose(a, np.eye(3)) for a in A)
        images = frame.images.float() if identity else warp_images(frame.images.float(), A, out_size)
        bev, visibility = (self.labels or _EVERY_BOX).labels_and_visibility(self.grid, boxes)
        return {
            "images": images,
            "intrinsics": torch.from_numpy(K).float(),
            "extrinsics": torch.from_numpy(E).float(),
            "bev": bev,
            "visibility": visibility,
        }


def _as_sets(value: Any, default_name: str) -> dict[str, Sequence[Frame]]:
    if value is None:
        return {}
    if isinstance(value, Mapping):
        return {str(k): v for k, v in value.items()}
    return {default_name: value}


class BEVDataModule(L.LightningDataModule):
    """Batches for training and per-rig evaluation from sequences of frames.

    Args:
        grid: the BEV grid of the labels.
        train: frames to train on (a sequence, or a list of sequences that are concatenated, e.g.
            source frames plus synthesized ones).
        val, test: a sequence of frames, or a mapping ``{rig name: frames}``; each entry becomes
            one dataloader and, in :class:`~vrkit.training.BEVTask`, one metric and log entry.
        image_size: ``(W, H)`` the images are resized to (multiples of the model's stride).
        augment: :class:`ImageAugmentation` (or its options as a dict) for training.
        extrinsic_augment: :class:`ExtrinsicAugmentation` (or a dict) for training.
        calibration: ``{eval set name: rig}``: pass that rig's calibration instead of the frames'
            own for that set (source*).
        batch_size, num_workers, seed: loader settings.
    """

    def __init__(
        self,
        grid: BEVGrid,
        train: Sequence[Frame] | Sequence[Sequence[Frame]] | None = None,
        val: Sequence[Frame] | Mapping[str, Sequence[Frame]] | None = None,
        test: Sequence[Frame] | Mapping[str, Sequence[Frame]] | None = None,
        *,
        image_size: tuple[int, int] | None = None,
        augment: ImageAugmentation | Mapping[str, Any] | None = None,
        extrinsic_augment: ExtrinsicAugmentation | Mapping[str, Any] | None = None,
        calibration: Mapping[str, Any] | None = None,
        batch_size: int = 4,
        num_workers: int = 0,
        seed: int = 0,
    ):
        super().__init__()
        self.grid = grid
        self.image_size = tuple(image_size) if image_size is not None else None
        self.augment = ImageAugmentation(**augment) if isinstance(augment, Mapping) else augment
        self.extrinsic_augment = ExtrinsicAugmentation(**extrinsic_augment) if isinstance(extrinsic_augment, Mapping) else extrinsic_augment
        self.batch_size, self.num_workers, self.seed = int(batch_size), int(num_workers), int(seed)
        self.train_frames = train
        self.val_sets = _as_sets(val, "val")
        self.test_sets = _as_sets(test, "test")
        self.calibration = dict(calibration or {})
        unknown = set(self.calibration) - set(self.val_sets) - set(self.test_sets)
        if unknown:
            raise ConfigError(f"calibration names unknown evaluation sets {sorted(unknown)}; known: {sorted(set(self.val_sets) | set(self.test_sets))}", key="data.calibration")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {batch_size}", key="data.batch_size")

    @classmethod
    def from_adapter(
        cls,
        adapter: DatasetAdapter,
        grid: BEVGrid,
        *,
        rig=None,
        eval_rigs: Mapping[str, Any] | Sequence[Any] | None = None,
        train_split: str = "train",
        val_split: str | None = "val",
        test_split: str = "test",
        source_star: bool = False,
        **options: Any,
    ) -> "BEVDataModule":
        """Train on ``adapter``'s ``rig`` (default its source rig), evaluate on each of ``eval_rigs``.

        ``eval_rigs`` is a mapping ``{name: rig}`` or a list of rigs (named by ``rig.name``);
        default: the training rig only. With ``source_star``, every evaluation set is fed the
        training rig's calibration instead of its own.
        """
        train_rig = adapter.check_rig(rig)
        if eval_rigs is None:
            eval_rigs = {train_rig.name: train_rig}
        elif not isinstance(eval_rigs, Mapping):
            eval_rigs = {r.name: r for r in eval_rigs}
        splits = adapter.splits()
        train = adapter.frames(train_split, train_rig)
        val = {train_rig.name: adapter.frames(val_split, train_rig)} if val_split and val_split in splits else None
        test = {name: adapter.frames(test_split, r) for name, r in eval_rigs.items()}
        calibration = {name: train_rig for name in test} if source_star else None
        return cls(grid, train, val, test, calibration=calibration, **options)

    @property
    def eval_names(self) -> list[str]:
        """Names of the test sets, in dataloader order (the ``<rig name>`` of ``test/iou/<rig name>``)."""
        return list(self.test_sets)

    @property
    def val_names(self) -> list[str]:
        return list(self.val_sets)

    def _dataset(self, frames: Sequence[Frame], train: bool, name: str | None = None) -> BEVFrameDataset:
        return BEVFrameDataset(
            frames,
            self.grid,
            self.image_size,
            self.augment if train else None,
            self.extrinsic_augment if train else None,
            self.calibration.get(name) if name else None,
            self.seed,
        )

    def train_dataset(self) -> Dataset:
        frames = self.train_frames
        if frames is None:
            raise ConfigError("this data module has no training frames", key="data.train")
        if len(frames) and not isinstance(frames[0], Frame):  # a list of sequences
            return ConcatDataset([self._dataset(f, True) for f in frames])
        return self._dataset(frames, True)

    def _loader(self, dataset: Dataset, shuffle: bool) -> DataLoader:
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            drop_last=shuffle and len(dataset) > self.batch_size,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_dataset(), shuffle=True)

    def val_dataloader(self) -> list[DataLoader]:
        return [self._loader(self._dataset(f, False, n), False) for n, f in self.val_sets.items()]

    def test_dataloader(self) -> list[DataLoader]:
        return [self._loader(self._dataset(f, False, n), False) for n, f in self.test_sets.items()]
