import math

import pytest
import torch

from vrkit.data import BEVGrid, Boxes3D
from vrkit.errors import ConfigError, ShapeError
from vrkit.geometry import rotation_x


def test_shape_and_cell_centres_follow_design_convention():
    grid = BEVGrid(x=(0.0, 50.0), y=(-25.0, 25.0), resolution=0.5)
    assert grid.shape == (1, 100, 100)
    centres = grid.cell_centers()
    # cell (i, j) centre = (x_min + (i + 0.5) res, y_min + (j + 0.5) res): i forward, j left.
    assert centres[0, 0].tolist() == [0.25, -24.75]
    assert centres[3, 7].tolist() == [1.75, -21.25]
    i, j, inside = grid.cell_index(torch.tensor([[1.75, -21.25], [60.0, 0.0]]))
    assert (i.tolist(), j.tolist(), inside.tolist()) == ([3, 120], [7, 50], [True, False])


def test_upright_box_marks_exactly_the_cells_whose_centres_it_covers():
    grid = BEVGrid(x=(0.0, 10.0), y=(-5.0, 5.0), resolution=1.0)
    # x in [1, 4], y in [-1, 1]: centres x = 1.5, 2.5, 3.5 and y = -0.5, 0.5.
    boxes = Boxes3D.from_yaw([[2.5, 0.0, 0.5]], [[3.0, 2.0, 1.0]], [0.0], ["vehicle.car"])
    bev = grid.rasterize(boxes)
    assert bev.dtype == torch.float32
    assert sorted(map(tuple, bev[0].nonzero().tolist())) == [(i, j) for i in (1, 2, 3) for j in (4, 5)]


def test_rotated_box_and_boundary_centres_count_as_inside():
    grid = BEVGrid(x=(0.0, 10.0), y=(-5.0, 5.0), resolution=1.0)
    # Turned 90 degrees: covers x in [4, 6], y in [-1.5, 1.5]; y = +-1.5 centres lie on the edge.
    boxes = Boxes3D.from_yaw([[5.0, 0.0, 0.5]], [[3.0, 2.0, 1.0]], [math.pi / 2], ["vehicle.car"])
    cells = sorted(map(tuple, grid.rasterize(boxes)[0].nonzero().tolist()))
    assert cells == [(i, j) for i in (4, 5) for j in (3, 4, 5, 6)]


def test_diagonal_box_against_brute_force_point_in_rectangle():
    grid = BEVGrid(x=(-10.0, 10.0), y=(-10.0, 10.0), resolution=0.25)
    yaw = 0.6
    boxes = Boxes3D.from_yaw([[1.3, -2.1, 0.8]], [[4.6, 1.9, 1.6]], [yaw], ["vehicle.truck"])
    c = grid.cell_centers() - torch.tensor([1.3, -2.1], dtype=torch.float64)
    u = c[..., 0] * math.cos(yaw) + c[..., 1] * math.sin(yaw)
    v = -c[..., 0] * math.sin(yaw) + c[..., 1] * math.cos(yaw)
    expected = (u.abs() <= 2.3) & (v.abs() <= 0.95)
    assert torch.equal(grid.rasterize(boxes)[0].bool(), expected)


def test_tilted_box_uses_its_ground_projection():
    grid = BEVGrid(x=(-4.0, 4.0), y=(-4.0, 4.0), resolution=0.5)
    # A 2 x 2 x 2 cube rolled 45 degrees about x spans |y| <= sqrt(2) on the ground.
    boxes = Boxes3D(
        center=torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64),
        size=torch.tensor([[2.0, 2.0, 2.0]], dtype=torch.float64),
        rotation=torch.as_tensor(rotation_x(math.pi / 4))[None],
        category=("vehicle.car",),
    )
    bev = grid.rasterize(boxes)[0]
    ys = grid.cell_centers()[0, :, 1]
    assert bev[8].bool().tolist() == (ys.abs() <= math.sqrt(2)).tolist()
    assert bev[:, 0].sum() == 0


def test_classes_visibility_and_channels():
    grid = BEVGrid(x=(0.0, 8.0), y=(-4.0, 4.0), resolution=1.0, classes={"car": ("vehicle.car",), "ped": ("human.*",)})
    boxes = Boxes3D.from_yaw(
        [[2.5, 0.5, 0.5], [5.5, -1.5, 0.9], [6.5, 2.5, 0.5]],
        [[1.0, 1.0, 1.0], [0.6, 0.6, 1.8], [1.0, 1.0, 1.0]],
        [0.0, 0.0, 0.0],
        ["vehicle.car", "human.pedestrian.adult", "movable_object.barrier"],
        visibility=[0.1, 1.0, 1.0],
    )
    bev = grid.rasterize(boxes)
    assert bev.shape == (2, 8, 8)
    assert bev[0].sum() == 1 and bev[0, 2, 4] == 1
    assert bev[1].sum() == 1 and bev[1, 5, 2] == 1
    assert grid.rasterize(boxes, min_visibility=0.4)[0].sum() == 0


def test_box_outside_grid_and_partially_outside():
    grid = BEVGrid(x=(0.0, 4.0), y=(-2.0, 2.0), resolution=1.0)
    boxes = Boxes3D.from_yaw([[100.0, 0.0, 0.5], [3.5, 0.5, 0.5]], [[2, 2, 1], [3, 0.8, 1]], [0.0, 0.0], ["vehicle.car"] * 2)
    bev = grid.rasterize(boxes)[0]
    assert sorted(map(tuple, bev.nonzero().tolist())) == [(2, 2), (3, 2)]


def test_bad_grids_and_boxes_are_refused_with_one_line():
    with pytest.raises(ConfigError, match="grid.resolution"):
        BEVGrid(resolution=0.0)
    with pytest.raises(ConfigError, match="grid.x"):
        BEVGrid(x=(5.0, 1.0))
    with pytest.raises(ConfigError, match="whole number"):
        BEVGrid(x=(0.0, 10.0), resolution=0.3)
    with pytest.raises(ShapeError, match="size"):
        Boxes3D.from_yaw([[0, 0, 0]], [[0, 1, 1]], [0.0], ["vehicle.car"])
    with pytest.raises(ShapeError, match="category"):
        Boxes3D.from_yaw([[0, 0, 0]], [[1, 1, 1]], [0.0], [])


def test_boxes_transform_and_corners():
    boxes = Boxes3D.from_yaw([[1.0, 0.0, 0.0]], [[2.0, 1.0, 1.0]], [0.0], ["vehicle.car"])
    corners = boxes.corners()
    assert corners.shape == (1, 8, 3)
    assert corners[0, 0].tolist() == [2.0, 0.5, -0.5]
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.as_tensor(rotation_x(0.0))
    T[:3, 3] = torch.tensor([0.0, 0.0, 1.0])
    moved = boxes.transform(T.numpy())
    assert moved.center[0].tolist() == [1.0, 0.0, 1.0]
    assert moved.yaw[0] == pytest.approx(0.0)
    assert len(boxes.select([False])) == 0
