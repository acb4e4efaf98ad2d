"""The procedural world: conformance, determinism, distinct towns, traffic in view, lidar."""

import math

import numpy as np
import pytest
import torch

from vrkit.testing import check_dataset_adapter
from vrkit_procedural import CLASS_TABLE, ProceduralWorld
from vrkit_procedural.town import make_layout

SMALL = dict(ProceduralWorld.example_options(), frames_per_scene=4, image_size=(96, 54))


@pytest.fixture(scope="module", autouse=True)
def _cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("VRKIT_CACHE", str(tmp_path_factory.mktemp("cache")))
    yield
    mp.undo()


def test_conformance():
    check_dataset_adapter(ProceduralWorld)


def test_train_and_test_towns_differ_and_seeds_repeat():
    world = ProceduralWorld(**SMALL)
    train, test = world.scene_specs("train")[0], world.scene_specs("test")[0]
    assert train.town_seed != test.town_seed
    a, b = make_layout(train.town_seed, 3), make_layout(test.town_seed, 3)
    assert [r.pos for r in a.xs] != [r.pos for r in b.xs]
    assert [r.pos for r in make_layout(train.town_seed, 3).xs] == [r.pos for r in a.xs]
    fa, fb = world.frames("train")[0], world.frames("test")[0]
    assert not torch.equal(fa.images, fb.images)


def test_frames_have_vehicles_in_view_labels_and_consistent_outputs():
    world = ProceduralWorld(**dict(SMALL, scenes={"train": 2}))
    frames = world.frames("train")
    counts, seen = [], []
    for f in frames:
        vehicles = [c.startswith("vehicle.") for c in f.boxes.category]
        counts.append(sum(vehicles))
        seen.append(bool(((f.boxes.visibility > 0) & torch.tensor(vehicles, dtype=torch.bool)).any()))
        assert f.images.shape == (1, 3, 54, 96) and f.depth.shape == (1, 1, 54, 96)
        # Pixels of a labelled instance carry that instance's vehicle/human class.
        ids = set(f.instances.unique().tolist()) - {0}
        assert set(f.boxes.instance[f.boxes.visibility > 0].tolist()) <= ids  # visible boxes are in the image
        for i in ids & set(f.boxes.instance.tolist()):
            cls = f.semantics[f.instances == i].unique().tolist()
            assert len(cls) == 1 and CLASS_TABLE[cls[0] - 1].split(".")[0] in ("vehicle", "human")
        # Sky has no depth and no class; everything else lies within the world.
        assert ((f.depth == 0) == (f.semantics == 0)).all()
    print(f"\nper-frame average number of labelled vehicles: {np.mean(counts):.1f}; frames with a vehicle in view: {np.mean(seen):.0%}")
    assert np.mean(seen) >= 0.5
    assert frames[1].neighbours == {-1: 0, 1: 2} and frames[0].neighbours == {1: 1}
    assert frames[0].ego_pose[:3, 3] is not None and not np.allclose(frames[0].ego_pose, frames[1].ego_pose)


def test_lidar_is_roof_mounted_and_agrees_with_dense_depth():
    f = ProceduralWorld(**SMALL).frames("train")[0]
    pts = f.lidar_points
    assert pts.shape[0] > 500 and pts.shape[1] == 3
    assert float(pts[:, 2].min()) > -0.5  # returns lie on or above the ground
    lidar, dense = f.lidar_depth[0, 0], f.depth[0, 0]
    both = (lidar > 0) & (dense > 0)
    assert both.sum() > 20
    # The lidar sits 0.8 m behind and 0.3 m above the camera: parallax moves a few edge pixels only.
    close = ((lidar[both] - dense[both]).abs() < 0.05 * dense[both] + 0.1).float().mean()
    assert close > 0.8


def test_calibration_jitter_is_per_scene_and_recorded():
    world = ProceduralWorld(**dict(SMALL, scenes={"train": 2}, calibration_jitter=(0.3, 0.02)))
    frames = world.frames("train")
    r0, r1 = frames[0].rig, frames[len(frames) - 1].rig
    src = world.source_rig()
    assert r0 != src and r1 != src and r0 != r1
    d = np.asarray(r0.cameras[0].sensor_to_ego) - np.asarray(src.cameras[0].sensor_to_ego)
    assert np.abs(d[:3, 3]).max() < 0.1 and np.abs(d[:3, :3]).max() < math.radians(2)
    assert frames[1].rig == r0  # one calibration per scene


def test_frames_pickle_for_data_loader_workers():
    import pickle

    frames = ProceduralWorld(**SMALL).frames("test")
    first = frames[0]
    again = pickle.loads(pickle.dumps(frames))
    assert len(again) == len(frames) and torch.equal(again[0].images, first.images)


def test_vehicles_keep_their_part_colours_in_one_mesh_each():
    from vrkit.render.usd import read_stage
    from vrkit_procedural import scene_stage
    from vrkit_procedural.shapes import _GLASS

    world = ProceduralWorld(**SMALL)
    contents = read_stage(scene_stage(world.scene_specs("train")[0], world.source_rig()), class_table=CLASS_TABLE)
    cars = [o for o in contents.scene.objects if o.category.startswith("vehicle")]
    assert cars
    palettes = [{tuple(c) for c in np.round(np.asarray(car.mesh.colors, dtype=float).reshape(-1, 3), 3)} for car in cars]
    for colours in palettes:
        assert len(colours) >= 3 and (0.5, 0.5, 0.5) not in colours  # body, glass, tyres: not the default grey
    assert sum(tuple(np.round(_GLASS, 3)) in colours for colours in palettes) >= len(cars) // 2
    assert len({o.name.split("#")[0] for o in cars}) == len(cars)  # one object per vehicle


def test_lidar_in_named_splits_only_and_the_same_images():
    world = ProceduralWorld(**dict(SMALL, scenes={"train": 1, "test": 1}, lidar=["train"]))
    everywhere = ProceduralWorld(**dict(SMALL, scenes={"train": 1, "test": 1}))
    train, test = world.frames("train")[0], world.frames("test")[0]
    assert train.lidar_points is not None and train.lidar_depth is not None
    assert test.lidar_points is None and test.lidar_depth is None
    assert torch.equal(test.images, everywhere.frames("test")[0].images)  # lidar changes no pixel
    assert ProceduralWorld(**dict(SMALL, lidar=[])).frames("train")[0].lidar_points is None


@pytest.mark.parametrize("value, message", [(["tset"], "unknown split 'tset'"), ("train", "a list of splits")])
def test_bad_lidar_splits_are_refused(value, message):
    from vrkit.errors import ConfigError

    with pytest.raises(ConfigError, match=message):
        ProceduralWorld(**dict(SMALL, lidar=value))
