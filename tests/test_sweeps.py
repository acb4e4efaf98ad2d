"""Sweep expansion: counts, inclusive ends, float-safe grids, zipped keys, names, units, errors."""

import math

import pytest

from vrkit.errors import ConfigError
from vrkit.rig import SweepPoint, apply_sweep, deltas_to_code, expand_sweep, format_deltas, preset, sweep_values


def test_range_is_inclusive_and_named():
    points = expand_sweep({"pitch": {"from": -20, "to": 20, "step": 4}})
    assert len(points) == 11
    assert points[0].name == "pitch-20" and points[5].name == "pitch+0" and points[-1].name == "pitch+20"
    assert points[-1].deltas == {"pitch": pytest.approx(math.radians(20))}
    assert points[5].deltas == {"pitch": 0.0}


def test_end_off_grid_is_excluded_and_float_steps_are_safe():
    assert sweep_values({"from": 0, "to": 10, "step": 4}) == [0.0, 4.0, 8.0]
    # 0.1 * 3 is 0.30000000000000004 > 0.3 in floating point; the end must still be included.
    assert sweep_values({"from": 0.0, "to": 0.3, "step": 0.1}) == [0.0, 0.1, 0.2, 0.3]
    assert sweep_values({"from": -0.4, "to": 0.4, "step": 0.2}) == [-0.4, -0.2, 0.0, 0.2, 0.4]
    assert sweep_values({"from": 8, "to": -8, "step": -8}) == [8.0, 0.0, -8.0]
    assert sweep_values({"from": 3, "to": 3, "step": 1}) == [3.0]


def test_explicit_values_and_units():
    points = expand_sweep({"height": [-0.5, 0.25, 1]})
    assert [p.name for p in points] == ["height-0.50", "height+0.25", "height+1.00"]
    assert [p.deltas["height"] for p in points] == [-0.5, 0.25, 1.0]  # metres stay metres
    yaw = expand_sweep({"yaw": [90]})[0]
    assert yaw.deltas["yaw"] == pytest.approx(math.pi / 2) and yaw.name == "yaw+90"
    assert expand_sweep({"roll": [-2.5]})[0].name == "roll-2.5"


def test_paired_sweep_zips():
    points = expand_sweep({"pitch": {"from": -8, "to": 8, "step": 4}, "height": {"from": -0.4, "to": 0.4, "step": 0.2}})
    assert [p.name for p in points] == [
        "pitch-8_height-0.40",
        "pitch-4_height-0.20",
        "pitch+0_height+0.00",
        "pitch+4_height+0.20",
        "pitch+8_height+0.40",
    ]
    assert points[0].deltas == {"pitch": pytest.approx(math.radians(-8)), "height": pytest.approx(-0.4)}


def test_mismatched_lengths_error_is_one_line():
    with pytest.raises(ConfigError) as info:
        expand_sweep({"pitch": [1, 2, 3], "height": [0.1, 0.2]}, file="r.yaml", key="rigs.sweeps[1]")
    msg = str(info.value)
    assert msg.startswith("r.yaml: rigs.sweeps[1]: ") and "pitch: 3, height: 2" in msg and "\n" not in msg


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"pich": [1]}, r"rigs\.sweeps\[0\]\.pich: unknown perturbation 'pich' \(did you mean 'pitch'\?\)"),
        ({"pitch": {"from": 0, "to": 4, "step": 0}}, r"pitch\.step: step must be non-zero"),
        ({"pitch": {"from": 0, "to": 4, "step": -1}}, r"pitch\.step: step -1 moves away"),
        ({"pitch": {"from": 0, "to": 4}}, r"rigs\.sweeps\[0\]\.pitch: missing required key 'step'"),
        ({"pitch": {"from": 0, "too": 4, "step": 1}}, r"pitch\.too: unknown key 'too' \(did you mean 'to'\?\)"),
        ({"pitch": ["a"]}, r"pitch\[0\]: expected a number"),
        ({"pitch": []}, r"pitch: expected at least one value"),
        ({}, "needs at least one perturbation"),
        ([1, 2], "expected a mapping"),
    ],
)
def test_errors(spec, message):
    with pytest.raises(ConfigError, match=message):
        expand_sweep(spec)


def test_apply_sweep_makes_named_perturbed_rigs():
    rig = preset("nuscenes_front")
    rigs = apply_sweep(rig, expand_sweep({"pitch": [-10, 0, 10]}))
    assert [r.name for r in rigs] == ["nuscenes_front@pitch-10", "nuscenes_front@pitch+0", "nuscenes_front@pitch+10"]
    assert rigs[2].cameras[0].optical_axis[2] == pytest.approx(math.sin(math.radians(10)))
    assert rigs[1].cameras == rig.cameras and dict(rigs[1].deltas) == {}
    assert rigs[0] == rig.perturb(pitch=math.radians(-10), name="nuscenes_front@pitch-10")


def test_unit_helpers():
    assert deltas_to_code({"pitch": 180, "depth": 1.5}) == {"pitch": pytest.approx(math.pi), "depth": 1.5}
    assert format_deltas({"height": 0.125, "yaw": -math.pi / 4}) == "yaw-45_height+0.125"
    assert SweepPoint("pitch+0", {"pitch": 0.0}).name == "pitch+0"
