"""Training and evaluation of BEV models: the Lightning task, the data module, augmentations, losses."""

from vrkit.training.checkpoint import load_weights, read_state_dict
from vrkit.training.augment import ExtrinsicAugmentation, ImageAugmentation, mirror_boxes, resize_crop_matrix, warp_images
from vrkit.training.distributed import per_rank_batch, processes
from vrkit.training.datamodule import BEVDataModule, BEVFrameDataset, frame_calibration, visibility_map
from vrkit.training.losses import bev_loss, sigmoid_focal_loss
from vrkit.training.task import IGNORE_INDEX, BEVTask, NonFiniteLossError, counted_cells

__all__ = [
    "BEVTask",
    "BEVDataModule",
    "BEVFrameDataset",
    "ImageAugmentation",
    "ExtrinsicAugmentation",
    "NonFiniteLossError",
    "IGNORE_INDEX",
    "counted_cells",
    "bev_loss",
    "sigmoid_focal_loss",
    "frame_calibration",
    "visibility_map",
    "mirror_boxes",
    "resize_crop_matrix",
    "warp_images",
    "load_weights",
    "read_state_dict",
    "per_rank_batch",
    "processes",
]
