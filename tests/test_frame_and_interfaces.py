import numpy as np
import pytest
import torch

from vrkit.data import Boxes3D, Frame
from vrkit.errors import ConfigError, ShapeError, UnsupportedRigError
from vrkit.interfaces import BEVModel, DatasetAdapter
from vrkit.data import BEVGrid
from vrkit.rig import preset


@pytest.fixture
def rig():
    return preset("nuscenes_front").resized(64, 32)


def test_frame_validates_shapes_against_its_rig(rig):
    frame = Frame(images=torch.rand(1, 3, 32, 64), rig=rig, token="a")
    assert frame.image_size == (64, 32)
    with pytest.raises(ShapeError, match="frame a: images are 32x64 but camera CAM_FRONT is 64x32"):
        Frame(images=torch.rand(1, 3, 64, 32), rig=rig, token="a")
    with pytest.raises(ShapeError, match="images: expected shape"):
        Frame(images=torch.rand(2, 3, 32, 64), rig=rig)
    with pytest.raises(ShapeError, match="floats"):
        Frame(images=torch.zeros(1, 3, 32, 64, dtype=torch.uint8), rig=rig)
    with pytest.raises(ShapeError, match="valid: expected a bool mask"):
        Frame(images=torch.rand(1, 3, 32, 64), rig=rig, valid=torch.ones(1, 1, 32, 64))
    with pytest.raises(ShapeError, match="depth: expected shape"):
        Frame(images=torch.rand(1, 3, 32, 64), rig=rig, depth=torch.ones(1, 32, 64))
    with pytest.raises(ShapeError, match="ego_pose"):
        Frame(images=torch.rand(1, 3, 32, 64), rig=rig, ego_pose=np.eye(3))


def test_frame_replace_revalidates(rig):
    frame = Frame(images=torch.rand(1, 3, 32, 64), rig=rig)
    boxes = Boxes3D.from_yaw([[5.0, 0.0, 0.8]], [[4.0, 2.0, 1.5]], [0.0], ["vehicle.car"])
    assert len(frame.replace(boxes=boxes).boxes) == 1
    with pytest.raises(ShapeError):
        frame.replace(rig=rig.resized(32, 16))


class _Recorded(DatasetAdapter):
    def __init__(self, rig):
        self._rig = rig

    def splits(self):
        return ("train",)

    def source_rig(self):
        return self._rig

    def frames(self, split, rig=None):
        self.check_split(split)
        rig = self.check_rig(rig)
        return [Frame(images=torch.zeros(1, 3, 32, 64), rig=rig)]


def test_recorded_adapter_refuses_foreign_rigs_and_unknown_splits(rig):
    data = _Recorded(rig)
    assert data.frames("train")[0].rig == rig
    with pytest.raises(UnsupportedRigError, match="cannot produce rig"):
        data.frames("train", rig.perturb(pitch=0.1))
    with pytest.raises(ConfigError, match="unknown split 'test'"):
        data.frames("test")


class _Mean(BEVModel):
    def __init__(self, grid):
        super().__init__(grid)
        self.w = torch.nn.Parameter(torch.ones(()))

    def forward(self, images, intrinsics, extrinsics):
        B = images.shape[0]
        return self.w * images.mean() * torch.ones(B, *self.grid.shape, device=images.device)


def test_bev_model_inputs_are_checked_before_forward(rig):
    model = _Mean(BEVGrid(x=(0, 10), y=(-5, 5), resolution=1.0))
    K, E = rig.intrinsics_tensor()[None], rig.extrinsics_tensor()[None]
    assert model(torch.rand(1, 1, 3, 32, 64), K, E).shape == (1, 1, 10, 10)
    with pytest.raises(ShapeError, match=r"intrinsics: expected shape \[1, 2, 3, 3\]"):
        model(torch.rand(1, 2, 3, 32, 64), K, E)
    with pytest.raises(ShapeError, match="extrinsics: expected finite"):
        model(torch.rand(1, 1, 3, 32, 64), K, E * float("nan"))
    with pytest.raises(ShapeError, match="expected"):
        model(torch.rand(1, 3, 32, 64), K, E)
    with pytest.raises(ConfigError, match="grid must be a vrkit.BEVGrid"):
        _Mean(grid=(0, 10))


def test_an_image_just_above_one_is_refused_with_its_own_value():
    """A synthesized 1.0000001 is named as it is, not rounded to the 1 the check allows."""
    from vrkit._checks import frame_problem
    from vrkit.data.frame import Frame
    from vrkit.testing.boring import boring_rig

    rig = boring_rig(width=8, height=4)
    images = torch.full((len(rig.cameras), 3, 4, 8), 0.5)
    images[0, 0, 0, 0] = torch.nextafter(torch.tensor(1.0), torch.tensor(2.0))
    problem = frame_problem(Frame(images=images, rig=rig), rig)
    assert problem is not None and problem.found == "images with values in [0.5, 1.0000001]"
