"""BEVDataModule and its augmentations: batches, and images, calibration and labels kept consistent."""

import math

import cv2
import numpy as np
import pytest
import torch

from vrkit.data import BEVGrid, Boxes3D, Frame
from vrkit.errors import DataError
from vrkit.rig import preset
from vrkit.training import BEVDataModule, BEVFrameDataset, ExtrinsicAugmentation, ImageAugmentation, mirror_boxes
from vrkit.training.toy import ToyBoxWorld, toy_rig

GRID = BEVGrid(x=(0.0, 32.0), y=(-16.0, 16.0), resolution=0.5)
BOX = Boxes3D.from_yaw([[12.0, 2.0, 0.8]], [[4.5, 1.9, 1.6]], [0.4], ["vehicle.car"])


def _box_mask(boxes, K, E, size):
    """Pixels covered by the convex hull of each box's projected corners (all in front of the camera)."""
    w, h = size
    pts = boxes.corners().reshape(-1, 3).numpy()
    cam = (pts - E[:3, 3]) @ E[:3, :3]
    assert (cam[:, 2] > 0.5).all()
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, np.round(cv2.convexHull(uv.astype(np.float32)) * 16).astype(np.int32), 1, shift=4)
    return mask.astype(bool)


def _box_frame():
    rig = preset("nuscenes_front").resized(320, 180)
    cam = rig.cameras[0]
    mask = _box_mask(BOX, cam.intrinsics, np.asarray(cam.sensor_to_ego), (320, 180))
    images = torch.from_numpy(mask.astype(np.float32))[None, None].expand(1, 3, -1, -1).contiguous()
    return Frame(images=images, rig=rig, boxes=BOX, token="box")


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


@pytest.mark.parametrize("flip", [0.0, 1.0])
def test_box_pixels_move_with_the_image_under_resize_crop_rotation_and_flip(flip):
    frame = _box_frame()
    aug = ImageAugmentation(resize=(0.85, 1.2), rotate_deg=8.0, flip=flip)
    ds = BEVFrameDataset([frame], GRID, image_size=(176, 96), augment=aug)
    for seed in range(3):
        s = ds.transform(frame, np.random.default_rng(seed))
        assert s["images"].shape == (1, 3, 96, 176)
        boxes = mirror_boxes(BOX) if flip else BOX
        K, E = s["intrinsics"][0].double().numpy(), s["extrinsics"][0].double().numpy()
        assert K[0, 0] > 0 and np.linalg.det(E[:3, :3]) == pytest.approx(1.0)
        predicted = _box_mask(boxes, K, E, (176, 96))
        drawn = s["images"][0, 0].numpy() > 0.5
        assert drawn.sum() > 200
        assert _iou(predicted, drawn) > 0.85
        torch.testing.assert_close(s["bev"], GRID.rasterize(boxes))


def test_a_flip_mirrors_the_labels_and_the_image():
    frame = _box_frame()
    plain = BEVFrameDataset([frame], GRID, image_size=(176, 96)).transform(frame)
    flipped = BEVFrameDataset([frame], GRID, image_size=(176, 96), augment=ImageAugmentation(resize=(1.0, 1.0), rotate_deg=0.0, flip=1.0)).transform(frame, np.random.default_rng(0))
    # The grid is symmetric in y, so mirrored labels are the labels flipped along j (left-right).
    torch.testing.assert_close(flipped["bev"], plain["bev"].flip(-1))
    torch.testing.assert_close(flipped["images"], plain["images"].flip(-1), atol=1e-5, rtol=0)
    # The box is on the left (y = +2 m): mirrored, its labels lie right of the centre line.
    j = torch.nonzero(flipped["bev"][0])[:, 1].float().mean()
    assert j < GRID.shape[2] / 2


def test_extrinsic_augmentation_rotates_rig_and_boxes_together():
    frame = _box_frame()
    aug = ExtrinsicAugmentation(yaw_deg=(10.0, 10.0), pitch_deg=(4.0, 4.0))
    s = BEVFrameDataset([frame], GRID, image_size=(176, 96), extrinsic_augment=aug).transform(frame, np.random.default_rng(0))
    E0 = np.asarray(frame.rig.cameras[0].sensor_to_ego)
    G = ExtrinsicAugmentation.rotation(math.radians(10.0), math.radians(4.0), 0.0, E0[:3, 3])
    E = s["extrinsics"][0].double().numpy()
    np.testing.assert_allclose(E, G @ E0, atol=1e-6)
    axis = E[:3, 2]  # optical axis in ego
    assert math.degrees(math.asin(axis[2])) == pytest.approx(4.0 + math.degrees(math.asin(E0[2, 2])), abs=0.05)  # looks up
    assert math.degrees(math.atan2(axis[1], axis[0])) == pytest.approx(10.0, abs=0.2)  # turned left
    moved = BOX.transform(G)
    torch.testing.assert_close(s["bev"], GRID.rasterize(moved))
    assert not torch.equal(s["bev"], GRID.rasterize(BOX))
    # The image is untouched, and the rotated boxes still project onto the car's pixels.
    predicted = _box_mask(moved, s["intrinsics"][0].double().numpy(), E, (176, 96))
    assert _iou(predicted, s["images"][0, 0].numpy() > 0.5) > 0.9


def test_batches_from_an_adapter_for_several_rigs():
    world = ToyBoxWorld(num_frames=3, rig=toy_rig(width=64, height=32))
    source = world.source_rig()
    target = source.perturb(pitch=math.radians(-4.0))
    grid = BEVGrid(x=(0.0, 32.0), y=(-16.0, 16.0), resolution=1.0)
    dm = BEVDataModule.from_adapter(world, grid, eval_rigs=[source, target], batch_size=2)
    assert dm.eval_names == [source.name, target.name]
    batch = next(iter(dm.train_dataloader()))
    assert batch["images"].shape == (2, 1, 3, 32, 64)
    assert batch["intrinsics"].shape == (2, 1, 3, 3) and batch["extrinsics"].shape == (2, 1, 4, 4)
    assert batch["bev"].shape == batch["visibility"].shape == (2, 1, 32, 32)
    loaders = dm.test_dataloader()
    tgt = next(iter(loaders[1]))
    torch.testing.assert_close(tgt["extrinsics"][0], target.extrinsics_tensor())


def test_source_star_feeds_the_source_calibration_with_target_images():
    world = ToyBoxWorld(num_frames=2, rig=toy_rig(width=64, height=32))
    source = world.source_rig()
    target = source.perturb(pitch=math.radians(8.0), height=0.3)
    grid = BEVGrid(x=(0.0, 32.0), y=(-16.0, 16.0), resolution=1.0)
    star = BEVDataModule.from_adapter(world, grid, eval_rigs={"pitch8": target}, source_star=True)
    plain = BEVDataModule.from_adapter(world, grid, eval_rigs={"pitch8": target})
    a, b = next(iter(star.test_dataloader()[0])), next(iter(plain.test_dataloader()[0]))
    torch.testing.assert_close(a["images"], b["images"])
    torch.testing.assert_close(a["bev"], b["bev"])
    torch.testing.assert_close(a["extrinsics"][0], source.extrinsics_tensor())
    torch.testing.assert_close(b["extrinsics"][0], target.extrinsics_tensor())


def test_training_frames_can_be_several_sequences():
    world = ToyBoxWorld(num_frames=2, rig=toy_rig(width=64, height=32))
    synthesized = [world.frames("val")[0]]  # stands in for frames from a view synthesizer
    dm = BEVDataModule(BEVGrid(x=(0.0, 32.0), y=(-16.0, 16.0), resolution=1.0), [world.frames("train"), synthesized], batch_size=1)
    assert len(dm.train_dataloader().dataset) == 3


def test_f_theta_frames_are_refused_until_rectified():
    rig = preset("drivesim_ftheta_front").resized(192, 108)
    frame = Frame(images=torch.zeros(1, 3, 108, 192), rig=rig, token="ft0")
    with pytest.raises(DataError, match="ft0.*rectify"):
        BEVFrameDataset([frame], GRID)[0]


def test_resize_matrix_follows_pixel_centres():
    from vrkit.training import resize_crop_matrix

    # Halving: output pixel 0 averages input pixels 0 and 1, so its centre is input u = 0.5.
    A = resize_crop_matrix((0.5, 0.5))
    np.testing.assert_allclose(A @ [0.5, 0.5, 1.0], [0.0, 0.0, 1.0])
    # A crop at (10, 4) moves every pixel by (-10, -4).
    np.testing.assert_allclose(resize_crop_matrix((1.0, 1.0), (10.0, 4.0)) @ [12.0, 7.0, 1.0], [2.0, 3.0, 1.0])


def test_toy_world_is_a_conforming_renderable_adapter():
    from vrkit.testing import check_dataset_adapter

    check_dataset_adapter(ToyBoxWorld)
    world = ToyBoxWorld(num_frames=2, rig=toy_rig(width=64, height=32))
    a, b = world.frames("train")[0], world.frames("train")[0]
    torch.testing.assert_close(a.images, b.images)
    assert not torch.equal(world.frames("train")[0].images, world.frames("test")[0].images)
    # Every kept box is seen by at least min_visible_pixels pixels.
    assert (a.boxes.visibility > 0).all()


def test_the_runners_fast_mirror_equals_the_datamodules_flip():
    """vrkit.prepared.mirror_sample flips stored tensors; the datamodule re-rasterises mirrored
    boxes. On a grid symmetric in y both give the same sample, bit for bit."""
    from vrkit.prepared import PreparedSamples, mirror_sample, pack_frames
    from vrkit.testing import BoringDataset

    grid = BEVGrid(x=(0.0, 24.0), y=(-10.0, 10.0), resolution=0.5)
    frames = BoringDataset(num_frames=3).frames("train")
    stored = PreparedSamples(pack_frames((frames[i] for i in range(3)), grid))
    flip_all = BEVFrameDataset(frames, grid, augment=ImageAugmentation(resize=(1.0, 1.0), rotate_deg=0.0, flip=1.0))
    for i in range(3):
        slow = flip_all.transform(frames[i], np.random.default_rng(i))
        fast = mirror_sample(stored[i])
        assert slow["bev"].sum() > 0
        assert torch.equal(fast["bev"], slow["bev"])
        for key in ("intrinsics", "extrinsics"):  # float32 here, float64 there before the cast
            assert torch.allclose(fast[key], slow[key], atol=1e-4), key
        assert torch.allclose(fast["images"], slow["images"], atol=1 / 255)  # stored as uint8
        assert torch.allclose(fast["visibility"], slow["visibility"], atol=1e-3)  # stored as float16


def test_rasterize_values_give_the_most_visible_box_per_cell():
    grid = BEVGrid(x=(0.0, 10.0), y=(-5.0, 5.0), resolution=1.0)
    boxes = Boxes3D.from_yaw([[3.0, 0.0, 0.5], [4.0, 0.0, 0.5], [50.0, 0.0, 0.5]], [[3.0, 1.0, 1.0]] * 3, [0.0] * 3,
                             ["vehicle.car"] * 3, visibility=[0.2, 0.7, 1.0])
    out = grid.rasterize(boxes, values=boxes.visibility)[0]
    # Cell centres at x = i + 0.5: the first box covers cells 1-4, the second 2-5 (edges inclusive).
    assert out[1, 5] == pytest.approx(0.2) and out[2, 5] == pytest.approx(0.7) and out[5, 5] == pytest.approx(0.7)
    assert out[6, 5] == 0 and float(out.max()) == pytest.approx(0.7)  # the third box lies off the grid


def test_labels_and_visibility_in_one_pass_equal_the_two_maps():
    from vrkit.training import visibility_map
    from vrkit.training.datamodule import labels_and_visibility

    grid = BEVGrid(x=(0.0, 10.0), y=(-5.0, 5.0), resolution=0.5)
    boxes = Boxes3D.from_yaw([[3.0, 0.0, 0.5], [4.0, 0.5, 0.5], [6.0, -2.0, 0.5]], [[3.0, 1.6, 1.0]] * 3, [0.0, 0.3, 0.0],
                             ["vehicle.car"] * 3, visibility=[0.0, 0.7, 0.4])
    bev, vis = labels_and_visibility(grid, boxes)
    assert torch.equal(bev, grid.rasterize(boxes)) and bev.sum() > 0
    assert torch.allclose(vis, visibility_map(grid, boxes))
    assert float(vis[bev > 0].min()) == 0.0  # an unseen box is still labelled, with visibility 0
