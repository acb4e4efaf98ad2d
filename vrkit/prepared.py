"""The runner's compact data format: frames materialised once into one tensor file per stage.

A *prepared* file (``frames.pt``, loadable with ``torch.load(weights_only=True)``) holds::

    images       [F, N, 3, H, W]  uint8 (0..255; the model sees images / 255)
    valid        [F, N, 1, H, W]  bool, or None (all pixels have content)
    intrinsics   [F, N, 3, 3]     float64, of the stored images
    extrinsics   [F, N, 4, 4]     float64, sensor_to_ego
    bev          [F, C, X, Y]     uint8 labels of the data's label definition on the recipe grid
    visibility   [F, C, X, Y]     float16, largest visibility of the boxes covering a cell
    ego_pose     [F, 4, 4]        float64 world_T_ego
    rig_index    [F]              int64 index into ``rigs`` (rig dicts as JSON strings)
    boxes        F dicts of tensors (ego frame) and category names
    source_index [F]              int64: the frame of the source split each frame came from
    tokens, scenes, timestamps    per frame
    labels                        the label definition as JSON (see :func:`prepared_labels`)

:class:`PreparedFrames` turns it back into :class:`~vrkit.data.Frame` objects (for synthesizers
and augmented training); :class:`PreparedSamples` serves training/evaluation samples straight
from the tensors (no re-rasterisation) when no augmentation is asked for.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from vrkit.data.bev import BEVGrid
from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.data.labels import LabelDefinition
from vrkit.errors import DataError
from vrkit.rig import RigSpec
from vrkit.training.augment import MIRROR_CAMERA, MIRROR_EGO, flip_matrix, resize_crop_matrix
from vrkit.training.datamodule import frame_calibration

__all__ = ["FRAMES_FILE", "pack_frames", "save_prepared", "load_prepared", "prepared_labels", "PreparedFrames",
           "PreparedSamples", "rig_calibration", "mirror_sample"]

FRAMES_FILE = "frames.pt"


def _boxes_to_dict(boxes: Boxes3D) -> dict[str, Any]:
    return {
        "center": boxes.center.detach().cpu().double(),
        "size": boxes.size.detach().cpu().double(),
        "rotation": boxes.rotation.detach().cpu().double(),
        "instance": boxes.instance.detach().cpu().long(),
        "visibility": boxes.visibility.detach().cpu().double(),
        "category": list(boxes.category),
    }


def _boxes_from_dict(d: dict[str, Any]) -> Boxes3D:
    return Boxes3D(d["center"], d["size"], d["rotation"], tuple(d["category"]), d["instance"], d["visibility"])


def pack_frames(
    frames: Iterable[Frame],
    grid: BEVGrid,
    *,
    labels: LabelDefinition | None = None,
    source_index: Sequence[int] | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Materialise ``frames`` into the prepared-file dict: labels of the definition ``labels``
    (default every box by cell centres) on ``grid``.

    Raises:
        DataError: there are no frames, or frames differ in camera count or image size.
    """
    cols: dict[str, list] = {k: [] for k in ("images", "valid", "intrinsics", "extrinsics", "bev", "visibility",
                                             "ego_pose", "rig_index", "boxes", "tokens", "scenes", "timestamps")}
    labels = labels or LabelDefinition()
    rigs: list[str] = []
    any_valid = False
    shape = None
    for k, frame in enumerate(frames):
        if shape is None:
            shape = tuple(frame.images.shape)
        elif tuple(frame.images.shape) != shape:
            raise DataError(f"frame {frame.token or k}: images {list(frame.images.shape)} differ from the first frame's {list(shape)}")
        K, E = frame_calibration(frame)
        rig_json = json.dumps(frame.rig.to_dict(), sort_keys=True)
        if rig_json not in rigs:
            rigs.append(rig_json)
        cols["rig_index"].append(rigs.index(rig_json))
        cols["images"].append((frame.images.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).cpu())
        cols["valid"].append(None if frame.valid is None else frame.valid.cpu())
        any_valid |= frame.valid is not None
        cols["intrinsics"].append(torch.from_numpy(K))
        cols["extrinsics"].append(torch.from_numpy(E))
        bev, visibility = labels.labels_and_visibility(grid, frame.boxes)
        cols["bev"].append(bev.to(torch.uint8))
        cols["visibility"].append(visibility.to(torch.float16))
        cols["ego_pose"].append(torch.from_numpy(np.asarray(frame.ego_pose, dtype=np.float64)))
        cols["boxes"].append(_boxes_to_dict(frame.boxes))
        cols["tokens"].append(str(frame.token))
        cols["scenes"].append(str(frame.scene))
        cols["timestamps"].append(float(frame.timestamp))
        if progress is not None:
            progress(k + 1)
    if shape is None:
        raise DataError("no frames to prepare: the split is empty")
    n = len(cols["images"])
    valid = None
    if any_valid:
        full = torch.ones(shape[0], 1, shape[2], shape[3], dtype=torch.bool)
        valid = torch.stack([full if v is None else v for v in cols["valid"]])
    return {
        "images": torch.stack(cols["images"]),
        "valid": valid,
        "intrinsics": torch.stack(cols["intrinsics"]),
        "extrinsics": torch.stack(cols["extrinsics"]),
        "bev": torch.stack(cols["bev"]),
        "visibility": torch.stack(cols["visibility"]),
        "ego_pose": torch.stack(cols["ego_pose"]),
        "rig_index": torch.tensor(cols["rig_index"], dtype=torch.long),
        "rigs": rigs,
        "boxes": cols["boxes"],
        "tokens": cols["tokens"],
        "scenes": cols["scenes"],
        "timestamps": cols["timestamps"],
        "source_index": torch.as_tensor(list(source_index) if source_index is not None else range(n), dtype=torch.long),
        "grid": json.dumps(grid.to_dict(), sort_keys=True),
        "labels": json.dumps(labels.to_dict(), sort_keys=True),
    }


def save_prepared(data: dict[str, Any], folder: Path) -> Path:
    path = Path(folder) / FRAMES_FILE
    torch.save(data, path)
    return path


def load_prepared(folder: Path) -> dict[str, Any]:
    path = Path(folder) / FRAMES_FILE
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise DataError(f"{path}: prepared frames are missing; run the stage that makes them") from None
    except Exception as err:  # a truncated or foreign file: one line, not a pickle traceback
        raise DataError(f"{path}: cannot read prepared frames ({type(err).__name__}: {err})") from None


def prepared_labels(data: dict[str, Any]) -> LabelDefinition:
    """The label definition a prepared file's labels were made with: what re-rasterising its
    frames (augmented or resized samples) must use too."""
    return LabelDefinition.from_dict(json.loads(data["labels"])) if "labels" in data else LabelDefinition()


class PreparedFrames(Sequence[Frame]):
    """The frames of a prepared file as :class:`Frame` objects (built on access).

    Args:
        data: a dict from :func:`load_prepared`.
        indices: which frames, in order (default: all).
    """

    def __init__(self, data: dict[str, Any], indices: Sequence[int] | None = None):
        self.data = data
        self.indices = list(range(len(data["images"]))) if indices is None else [int(i) for i in indices]
        self._rigs = [RigSpec.from_dict(json.loads(r)) for r in data["rigs"]]

    def __len__(self) -> int:
        return len(self.indices)

    def rig(self, i: int) -> RigSpec:
        return self._rigs[int(self.data["rig_index"][self.indices[i]])]

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        k = self.indices[i]
        d = self.data
        valid = None if d["valid"] is None else d["valid"][k]
        return Frame(
            images=d["images"][k].float() / 255.0,
            rig=self.rig(i),
            boxes=_boxes_from_dict(d["boxes"][k]),
            ego_pose=d["ego_pose"][k].numpy(),
            scene=d["scenes"][k],
            timestamp=d["timestamps"][k],
            token=d["tokens"][k],
            valid=valid,
        )


def rig_calibration(rig: RigSpec, image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(K [N, 3, 3], E [N, 4, 4])`` float64 of ``rig``, intrinsics scaled to ``image_size`` ``(W, H)``."""
    w, h = image_size
    Ks = [resize_crop_matrix((w / c.width, h / c.height)) @ c.intrinsics for c in rig.cameras]
    Es = [np.asarray(c.sensor_to_ego, dtype=np.float64) for c in rig.cameras]
    return torch.from_numpy(np.stack(Ks)), torch.from_numpy(np.stack(Es))


class PreparedSamples(Dataset):
    """Model samples straight from a prepared file: the batch dict of :class:`~vrkit.training.BEVDataModule`.

    Args:
        data: a dict from :func:`load_prepared`.
        indices: which frames (default: all).
        calibration: ``(K [N, 3, 3], E [N, 4, 4])`` passed instead of each frame's own (source*).
        flip: probability of mirroring a sample left to right (training), as
            :class:`~vrkit.training.ImageAugmentation` does: images flipped, ``K' = Fl K F``,
            ``E' = M E F`` and the labels mirrored in ``y``. Exact on the stored labels only for a
            grid symmetric in ``y`` (the runner checks), so no re-rasterisation is needed.
    """

    def __init__(self, data: dict[str, Any], indices: Sequence[int] | None = None,
                 calibration: tuple[torch.Tensor, torch.Tensor] | None = None, flip: float = 0.0):
        self.data = data
        self.indices = list(range(len(data["images"]))) if indices is None else [int(i) for i in indices]
        self.calibration = calibration
        self.flip = float(flip)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        k = self.indices[i]
        d = self.data
        K, E = (d["intrinsics"][k], d["extrinsics"][k]) if self.calibration is None else self.calibration
        sample = {
            "images": d["images"][k].float() / 255.0,
            "intrinsics": K.float(),
            "extrinsics": E.float(),
            "bev": d["bev"][k].float(),
            "visibility": d["visibility"][k].float(),
        }
        # torch's RNG: seeded by Lightning per run and per DataLoader worker.
        if self.flip and float(torch.rand(())) < self.flip:
            sample = mirror_sample(sample)
        return sample


def mirror_sample(sample: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A sample seen in a mirror (ego ``y -> -y``): see :mod:`vrkit.training.augment`'s convention."""
    W = sample["images"].shape[-1]
    Fl = torch.as_tensor(flip_matrix(W), dtype=torch.float32)
    Fc = torch.as_tensor(MIRROR_CAMERA, dtype=torch.float32)
    Me = torch.as_tensor(MIRROR_EGO, dtype=torch.float32)
    return {
        "images": sample["images"].flip(-1),
        "intrinsics": Fl @ sample["intrinsics"] @ Fc[:3, :3],
        "extrinsics": Me @ sample["extrinsics"] @ Fc,
        "bev": sample["bev"].flip(-1),
        "visibility": sample["visibility"].flip(-1),
    }
