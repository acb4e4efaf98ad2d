"""Conformance checks for :class:`~vrkit.interfaces.ViewSynthesizer` plugins.

Each check takes the plugin (a class, built with ``example_options()``, or a no-argument
factory), builds fresh instances under a fixed seed, fits them on a few
:class:`~vrkit.testing.boring.BoringDataset` frames when the class sets ``requires_fit``, and
raises :class:`~vrkit.testing.ConformanceError` on the first broken rule. The test frames come
from a two-camera rig (nuScenes CAM_FRONT and its neighbour at 64 x 32).
"""

from __future__ import annotations

import io
import math
from typing import Any

import torch

from vrkit._checks import frame_problem
from vrkit.errors import ConfigError
from vrkit.testing._base import Check, build, build_failure, fail, plugin_label

__all__ = ["SYNTHESIZER_CHECKS", "FIT_TRAINER", "check_view_synthesizer"]

#: Lightning Trainer options for the tiny fit the checks run (a few steps, no logging or files).
FIT_TRAINER: dict[str, Any] = {
    "max_steps": 2,
    "max_epochs": 1,
    "accelerator": "cpu",
    "devices": 1,
    "logger": False,
    "enable_checkpointing": False,
    "enable_progress_bar": False,
    "enable_model_summary": False,
}

#: Identity re-rendering may blur a learned synthesizer a little, never more than this.
IDENTITY_MEAN_ABS_ERROR = 0.02
IDENTITY_MIN_VALID = 0.9


def _subject(plugin: Any) -> str:
    return f"View synthesizer {plugin_label(plugin)}"


def _data():
    from vrkit.testing.boring import BoringDataset

    return BoringDataset(num_frames=3, preset="nuscenes_6cam", width=64, height=32, cameras=2)


def _frame():
    return _data().frames("train")[1]


def _make(plugin: Any, seed: int = 0, fit: bool = True):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        try:
            synth = build(plugin)
        except Exception as err:
            raise build_failure(_subject(plugin), err) from err
        if fit and getattr(synth, "requires_fit", False):
            _fit(plugin, synth)
    return synth


def _fit(plugin: Any, synth) -> None:
    try:
        synth.fit(_data().frames("train"), trainer=dict(FIT_TRAINER))
    except Exception as err:
        raise fail(_subject(plugin), "fit on 3 boring frames with a 2-step trainer", f"{type(err).__name__}: {err}") from err


def _synth(plugin: Any, synth, frame, target, what: str):
    try:
        return synth.synthesize(frame, target)
    except Exception as err:
        raise fail(_subject(plugin), f"synthesize {what}", f"{type(err).__name__}: {err}") from err


def _target(frame):
    """The frame's rig turned 3 deg left, pitched 2 deg up and resized to 96 x 48."""
    return frame.rig.perturb(yaw=math.radians(3.0), pitch=math.radians(2.0)).resized(96, 48)


def check_identity(plugin: Any) -> None:
    """Re-rendering into the frame's own rig returns the input on valid pixels, and most pixels are valid."""
    synth = _make(plugin)
    frame = _frame()
    out = _synth(plugin, synth, frame, frame.rig, "into the frame's own rig")
    valid = out.valid.expand_as(out.images)
    share = float(out.valid.float().mean())
    if share < IDENTITY_MIN_VALID:
        raise fail(_subject(plugin), f"mark at least {IDENTITY_MIN_VALID:.0%} of pixels valid for an identity rig change", f"{share:.1%}")
    err = float((out.images - frame.images).abs()[valid].mean())
    if err > IDENTITY_MEAN_ABS_ERROR:
        raise fail(_subject(plugin), f"return the input for an identity rig change (mean error <= {IDENTITY_MEAN_ABS_ERROR})", f"a mean absolute error of {err:.3g}")


def check_output_rig_and_shapes(plugin: Any) -> None:
    """The output frame has the target rig, images of the target size and a bool valid mask ``[N, 1, H, W]``."""
    synth = _make(plugin)
    frame = _frame()
    target = _target(frame)
    out = _synth(plugin, synth, frame, target, "into a turned rig resized to 96x48")
    problem = frame_problem(out, target, require_valid=True)
    if problem is not None:
        raise fail(_subject(plugin), f"return {problem.expected} for a 96x48 target", problem.found)


def check_boxes_unchanged(plugin: Any) -> None:
    """Labels live in the ego frame: boxes and ego pose pass through untouched."""
    synth = _make(plugin)
    frame = _frame()
    out = _synth(plugin, synth, frame, _target(frame), "into a turned rig")
    a, b = frame.boxes, out.boxes
    same = (
        len(a) == len(b)
        and a.category == b.category
        and all(torch.equal(getattr(a, f), getattr(b, f)) for f in ("center", "size", "rotation", "instance", "visibility"))
    )
    if not same:
        raise fail(_subject(plugin), "pass the frame's boxes through unchanged (they are in the ego frame)", f"{len(b)} boxes that differ from the input's {len(a)}")
    if not (out.ego_pose == frame.ego_pose).all():
        raise fail(_subject(plugin), "keep the frame's ego_pose", "a different ego_pose")


def check_refuses_mismatched_cameras(plugin: Any) -> None:
    """A target rig whose camera names differ from the frame's is refused with ConfigError."""
    from vrkit.rig import RigSpec

    synth = _make(plugin)
    frame = _frame()
    renamed = RigSpec("renamed", tuple(c.renamed(f"{c.name}_OTHER") for c in frame.rig.cameras))
    try:
        synth.synthesize(frame, renamed)
    except ConfigError:
        return
    except Exception as err:
        raise fail(_subject(plugin), "refuse a target rig with other camera names with vrkit.errors.ConfigError", f"{type(err).__name__}: {err}") from err
    raise fail(_subject(plugin), "refuse a target rig with other camera names with vrkit.errors.ConfigError", "no error")


def check_deterministic(plugin: Any) -> None:
    """The same seed and frame give the same images and valid mask, from one instance or two."""
    frame = _frame()
    target = _target(frame)
    a, b = _make(plugin, seed=0), _make(plugin, seed=0)
    outs = [_synth(plugin, s, frame, target, "into a turned rig") for s in (a, a, b)]
    for other in outs[1:]:
        if not (torch.allclose(outs[0].images, other.images, atol=1e-6) and torch.equal(outs[0].valid, other.valid)):
            diff = float((outs[0].images - other.images).abs().max())
            raise fail(_subject(plugin), "return the same frame for the same input and seed", f"a largest image difference of {diff:.3g}")


def check_state_dict_round_trip(plugin: Any) -> None:
    """``state_dict`` saved with ``torch.save`` and loaded (``weights_only=True``) into a fresh instance reproduces the output."""
    frame = _frame()
    target = _target(frame)
    a = _make(plugin, seed=0)
    b = _make(plugin, seed=1, fit=False)
    buf = io.BytesIO()
    try:
        torch.save(a.state_dict(), buf)
        buf.seek(0)
        b.load_state_dict(torch.load(buf, weights_only=True))
    except Exception as err:
        raise fail(_subject(plugin), "load its own state_dict (torch.load weights_only=True) into a new instance", f"{type(err).__name__}: {err}") from err
    oa, ob = _synth(plugin, a, frame, target, "into a turned rig"), _synth(plugin, b, frame, target, "into a turned rig after load_state_dict")
    if not (torch.allclose(oa.images, ob.images, atol=1e-6) and torch.equal(oa.valid, ob.valid)):
        diff = float((oa.images - ob.images).abs().max())
        raise fail(_subject(plugin), "give the same output after load_state_dict into a new (unfitted) instance", f"a largest image difference of {diff:.3g}")


#: A pure rotation's known answer: content seen along a ray lands where the turned camera sees that
#: ray, whatever the depth. Bright spots must land within this many pixels of it (resampling and a
#: learned mesh blur them a little; a synthesizer that ignores the target pose misses by ~7 px).
ROTATION_PEAK_TOLERANCE_PX = 1.5
#: The turn of that check: 8 deg of yaw moves content ~7 px in the 64 px wide CAM_FRONT image.
ROTATION_YAW_DEG = 8.0


def check_follows_rotation(plugin: Any) -> None:
    """A pure rotation of the target has a known answer (the rotation homography): bright spots
    seen by the source camera appear where the turned target camera sees the same rays."""
    frame = _frame()
    cam = frame.rig.cameras[0]
    h, w = cam.height, cam.width
    target = frame.rig.perturb(yaw=math.radians(ROTATION_YAW_DEG))
    # two spots left of centre in the first camera (a yaw to the left moves content right); for a
    # pure rotation their depth does not matter
    uv_s = torch.tensor([[0.3 * w, 0.45 * h], [0.5 * w, 0.6 * h]], dtype=torch.float64)
    points = cam.unproject_ego(uv_s, torch.full((2,), 20.0, dtype=torch.float64))
    uv_t, _, _ = target.cameras[0].project_ego(points)
    v, u = torch.meshgrid(torch.arange(float(h)), torch.arange(float(w)), indexing="ij")
    spots = sum(torch.exp(-((u - float(p[0])) ** 2 + (v - float(p[1])) ** 2) / (2 * 1.2**2)) for p in uv_s)
    images = frame.images.clone()
    images[0] = (0.1 + 0.8 * spots.clamp(max=1.0)).float().expand(3, h, w)
    out = _synth(plugin, _make(plugin), frame.replace(images=images), target, f"into the rig turned {ROTATION_YAW_DEG:g} deg")
    found = out.images[0].mean(0)
    for k, p in enumerate(uv_t):
        # the brightest pixel within 4 px of where the spot belongs
        x, y = float(p[0]), float(p[1])
        y0, y1, x0, x1 = max(int(y) - 4, 0), min(int(y) + 5, h), max(int(x) - 4, 0), min(int(x) + 5, w)
        window = found[y0:y1, x0:x1]
        peak = int(window.argmax())
        py, px = y0 + peak // window.shape[1], x0 + peak % window.shape[1]
        miss = math.hypot(px - x, py - y)
        if miss > ROTATION_PEAK_TOLERANCE_PX or float(window.max()) < 0.5:
            raise fail(_subject(plugin), f"move image content by the rotation homography for a pure rotation (a spot "
                       f"at source pixel ({float(uv_s[k][0]):.1f}, {float(uv_s[k][1]):.1f}) belongs at ({x:.1f}, {y:.1f}) "
                       f"within {ROTATION_PEAK_TOLERANCE_PX} px)",
                       f"the brightest pixel near it at ({px}, {py}), {miss:.1f} px away, value {float(window.max()):.2f}")


def check_fit(plugin: Any) -> None:
    """``fit()`` on a few boring frames runs (and is accepted and ignored when ``requires_fit`` is False)."""
    synth = _make(plugin, fit=False)
    _fit(plugin, synth)


SYNTHESIZER_CHECKS: tuple[Check, ...] = tuple(
    Check(f.__name__, f, "synthesizers")
    for f in (
        check_fit,
        check_identity,
        check_output_rig_and_shapes,
        check_follows_rotation,
        check_boxes_unchanged,
        check_refuses_mismatched_cameras,
        check_deterministic,
        check_state_dict_round_trip,
    )
)


def check_view_synthesizer(factory: Any) -> None:
    """Run every view-synthesizer check on ``factory``; raise :class:`ConformanceError` on the first failure.

    Example:
        >>> from vrkit.testing import BoringSynthesizer
        >>> check_view_synthesizer(BoringSynthesizer)
    """
    for check in SYNTHESIZER_CHECKS:
        check(factory)
