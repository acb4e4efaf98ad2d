"""Conformance checks for :class:`~vrkit.interfaces.BEVModel` plugins.

Each check takes the plugin (a class, built as ``cls(grid=grid, **cls.example_options())``, or a
factory called as ``factory(grid=grid)``) and an optional ``grid``; it builds fresh instances,
feeds small seeded inputs and raises :class:`~vrkit.testing.ConformanceError` on the first
broken rule.

Declared tolerance: a model whose parameters are legitimately unused by ``forward`` (e.g. a
pretrained backbone's classifier head) lists their names as shell patterns in the class
attribute ``unused_parameters: ClassVar[tuple[str, ...]]``; :func:`check_gradient_flow` then
exempts them (and reports the exempted fraction when it fails).
"""

from __future__ import annotations

import fnmatch
import io
import math
from typing import Any, Callable

import torch
from torch import nn

from vrkit._checks import logits_problem
from vrkit.data.bev import BEVGrid
from vrkit.errors import ShapeError
from vrkit.geometry.transforms import OPENCV_TO_EGO, rotation_z
from vrkit.testing._base import Check, ConformanceError, build, build_failure, example_grid, fail, plugin_class, plugin_label

__all__ = ["DEFAULT_GRID", "BEV_CHECKS", "bev_inputs", "check_bev_model"]

#: The grid checks use unless the caller or ``example_options()`` names one: two classes (so a
#: model hard-coding one channel fails), 32 x 24 cells of 1 m around the ego vehicle.
DEFAULT_GRID = BEVGrid(
    # Not square (32 x 24 cells): logits transposed to [B, C, Y, X] cannot pass for [B, C, X, Y].
    x=(-16.0, 16.0), y=(-12.0, 12.0), resolution=1.0,
    classes={"vehicle": ("vehicle.*",), "pedestrian": ("human.pedestrian.*",)},
)


def bev_inputs(
    batch: int,
    cameras: int,
    height: int,
    width: int,
    *,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Seeded, smooth random images with a plausible calibration (a ring of level cameras).

    Camera ``k`` sits 1.6 m above the ground and looks along ego yaw ``60 k`` degrees; its focal
    length gives a horizontal field of view of about 80 degrees.

    Returns:
        images ``[B, N, 3, H, W]`` in [0, 1], intrinsics ``[B, N, 3, 3]``, extrinsics ``[B, N, 4, 4]``
        (``sensor_to_ego``).

    Convention:
        Pixel centres at integer coordinates (OpenCV): ``cx = (W - 1) / 2``.
    """
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(batch * cameras, 3, max(height // 4, 1), max(width // 4, 1), generator=gen, dtype=torch.float64)
    images = torch.nn.functional.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=False)
    images = images.reshape(batch, cameras, 3, height, width).clamp(0, 1)
    f = 0.6 * width
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    E = torch.zeros(cameras, 4, 4, dtype=torch.float64)
    for k in range(cameras):
        E[k, :3, :3] = rotation_z(torch.tensor(math.radians(60.0 * k), dtype=torch.float64)) @ torch.from_numpy(OPENCV_TO_EGO)
        E[k, :3, 3] = torch.tensor([1.0, 0.0, 1.6], dtype=torch.float64)
        E[k, 3, 3] = 1.0
    intrinsics = K.expand(batch, cameras, 3, 3)
    extrinsics = E.expand(batch, cameras, 4, 4)
    return tuple(t.to(device=device, dtype=dtype).contiguous() for t in (images, intrinsics, extrinsics))  # type: ignore[return-value]


# -- helpers -------------------------------------------------------------------------------------


def _subject(plugin: Any) -> str:
    return f"BEV model {plugin_label(plugin)}"


def _grid(plugin: Any, grid: BEVGrid | None) -> BEVGrid:
    return grid or example_grid(plugin) or DEFAULT_GRID


def _stride(model: nn.Module) -> int:
    return max(int(getattr(model, "image_stride", 1) or 1), 1)


def _sizes(stride: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """Two (H, W) image sizes, both multiples of ``stride``: about 32 x 64 and 48 x 96."""
    up = lambda v: stride * max(math.ceil(v / stride), 1)
    h1, w1 = up(32), up(64)
    h2, w2 = h1 + up(16), w1 + up(32)
    return (h1, w1), (h2, w2)


def _make(plugin: Any, grid: BEVGrid, seed: int = 0) -> nn.Module:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        try:
            model = build(plugin, grid=grid)
        except ConformanceError:
            raise
        except Exception as err:
            raise build_failure(_subject(plugin), err) from err
    if not isinstance(model, nn.Module):
        raise fail(_subject(plugin), "be a torch.nn.Module", f"a {type(model).__name__}")
    return model


def _run(plugin: Any, model: nn.Module, inputs, what: str) -> torch.Tensor:
    try:
        return model(*inputs)
    except Exception as err:
        raise fail(_subject(plugin), f"run on {what}", f"{type(err).__name__}: {err}") from err


def _default_inputs(model: nn.Module, batch: int = 2, cameras: int = 2, seed: int = 0, **kw):
    (h, w), _ = _sizes(_stride(model))
    return bev_inputs(batch, cameras, h, w, seed=seed, **kw)


def _differs(a: torch.Tensor, b: torch.Tensor) -> bool:
    return bool((a.detach() - b.detach()).abs().max() > 1e-6 * (1.0 + a.detach().abs().max()))


def _close(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-6) -> bool:
    return a.shape == b.shape and torch.allclose(a.detach(), b.detach(), atol=atol, rtol=1e-5)


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> str:
    if a.shape != b.shape:
        return f"shapes {list(a.shape)} and {list(b.shape)}"
    return f"a largest difference of {float((a.detach() - b.detach()).abs().max()):.3g}"


# -- checks --------------------------------------------------------------------------------------


def check_output_shape(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Logits are ``[B, C, X, Y] == [B, *grid.shape]`` for 1 and 2 cameras and a batch of 2."""
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    (h, w), _ = _sizes(_stride(model))
    for cameras in (1, 2):
        with torch.no_grad():
            out = _run(plugin, model, bev_inputs(2, cameras, h, w), f"2 x {cameras} camera(s) of {w}x{h}")
        problem = logits_problem(out, [2, *grid.shape], values=False)  # values: check_output_dtype
        if problem is not None:
            raise fail(_subject(plugin), f"return {problem.expected} for {cameras} camera(s)", problem.found)


def check_output_dtype(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Logits are finite floats of the input's dtype (float32 here)."""
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    with torch.no_grad():
        out = _run(plugin, model, _default_inputs(model), "float32 inputs")
    if not out.is_floating_point() or out.dtype != torch.float32:
        raise fail(_subject(plugin), "return float32 logits for float32 inputs", f"dtype {out.dtype}")
    problem = logits_problem(out, list(out.shape))
    if problem is not None:
        raise fail(_subject(plugin), f"return {problem.expected}", problem.found)


def check_image_sizes(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Two image sizes divisible by ``image_stride`` both work (intrinsics follow the size)."""
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    for h, w in _sizes(_stride(model)):
        with torch.no_grad():
            out = _run(plugin, model, bev_inputs(1, 2, h, w), f"{w}x{h} images (stride {_stride(model)})")
        if list(out.shape) != [1, *grid.shape]:
            raise fail(_subject(plugin), f"return [1, *grid.shape] = {[1, *grid.shape]} for {w}x{h} images", f"shape {list(out.shape)}")


def check_device(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Outputs live on the inputs' device; all state is registered so it follows ``.to(device)``.

    On a CPU-only machine this checks the output device and that no sub-module keeps a plain
    tensor attribute (which ``.to()`` would not move); with CUDA it also runs the model on the GPU
    and compares with the CPU result.
    """
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    stray = [
        f"{mod_name or type(model).__name__}.{attr}"
        for mod_name, module in model.named_modules()
        for attr, value in vars(module).items()
        if isinstance(value, torch.Tensor) and not isinstance(value, nn.Parameter)
    ]
    if stray:
        raise fail(
            _subject(plugin),
            "register every tensor it keeps as a parameter or buffer (so it follows .to(device))",
            f"plain tensor attribute(s) {', '.join(stray[:5])}",
        )
    inputs = _default_inputs(model)
    with torch.no_grad():
        out = _run(plugin, model, inputs, "CPU inputs")
    if out.device != inputs[0].device:
        raise fail(_subject(plugin), "return logits on the inputs' device cpu", f"device {out.device}")
    if torch.cuda.is_available():
        dev = torch.device("cuda")
        model.to(dev)
        wrong = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.device.type != "cuda"]
        if wrong:
            raise fail(_subject(plugin), "move all parameters and buffers with .to('cuda')", f"{', '.join(wrong[:5])} left behind")
        with torch.no_grad():
            out_gpu = _run(plugin, model, [t.to(dev) for t in inputs], "CUDA inputs")
        if out_gpu.device.type != "cuda":
            raise fail(_subject(plugin), "return logits on the inputs' device cuda", f"device {out_gpu.device}")
        if not _close(out_gpu.cpu(), out, atol=1e-3 * (1 + float(out.abs().max()))):
            raise fail(_subject(plugin), "give the same logits on CUDA as on the CPU", _max_diff(out_gpu.cpu(), out))


def check_follows_dtype(plugin: Any, grid: BEVGrid | None = None) -> None:
    """After ``model.double()``, float64 inputs give float64 logits: nothing hard-codes a dtype.

    This is the CPU stand-in for device independence: tensors made with a hard-coded dtype or
    device, or kept outside the module's registries, do not follow ``.to()`` either.
    """
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).double().eval()
    with torch.no_grad():
        out = _run(plugin, model, _default_inputs(model, dtype=torch.float64), "float64 inputs after model.double()")
    if out.dtype != torch.float64:
        raise fail(_subject(plugin), "return float64 logits after model.double() with float64 inputs", f"dtype {out.dtype}")


#: Largest difference between bfloat16-autocast and float32 logits, relative to ``1 + max |logit|``.
#: bfloat16 keeps 8 significant bits (rounding 2^-9 = 0.002 per operation); vrkit's models measure
#: 0.0003-0.005 in eval mode, so 0.05 leaves a tenfold margin and still catches geometry that
#: autocast has quietly computed in bfloat16 (a pixel's worth of error in the projection).
MIXED_PRECISION_TOLERANCE = 0.05


def check_mixed_precision(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Under bfloat16 autocast (Lightning's ``bf16-mixed``, which ``trainer.precision: auto`` picks
    where the device computes bfloat16 natively) the model runs, its eval-mode logits stay within
    :data:`MIXED_PRECISION_TOLERANCE` of float32's, and a training step's gradients are finite.

    Parts that need float32 (sparse products, which have no bfloat16 kernels, or projective
    geometry) must run outside autocast, as the LSS pooling does: ``torch.autocast(device_type,
    enabled=False)`` around them, with float32 inputs. A model whose class sets
    ``mixed_precision = False`` is never trained in bfloat16 under ``auto``, so it is not checked.
    """
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    if not getattr(model, "mixed_precision", True):
        return
    inputs = _default_inputs(model)
    device = inputs[0].device.type
    with torch.no_grad():
        full = _run(plugin, model, inputs, "float32 inputs")
        try:
            with torch.autocast(device, dtype=torch.bfloat16):
                mixed = model(*inputs)
        except Exception as err:
            raise fail(_subject(plugin), "run under bfloat16 autocast (trainer.precision bf16-mixed)", f"{type(err).__name__}: {err}") from err
    if not isinstance(mixed, torch.Tensor) or list(mixed.shape) != list(full.shape) or not mixed.is_floating_point():
        found = f"{mixed.dtype} shape {list(mixed.shape)}" if isinstance(mixed, torch.Tensor) else f"a {type(mixed).__name__}"
        raise fail(_subject(plugin), f"return float logits of shape {list(full.shape)} under bfloat16 autocast", found)
    if not torch.isfinite(mixed).all():
        raise fail(_subject(plugin), "return finite logits under bfloat16 autocast", "NaN or infinite values")
    worst = float((mixed.float() - full).abs().max()) / (1.0 + float(full.abs().max()))
    if worst > MIXED_PRECISION_TOLERANCE:
        raise fail(_subject(plugin), f"give logits under bfloat16 autocast within {MIXED_PRECISION_TOLERANCE} of float32's "
                   "(relative to 1 + max |logit|)", f"{worst:.3g}")
    model.train()
    try:
        with torch.autocast(device, dtype=torch.bfloat16):
            out = model(*inputs)
        weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(1)).to(out.device)
        (out.float() * weights).sum().backward()
    except Exception as err:
        raise fail(_subject(plugin), "train under bfloat16 autocast (forward and backward)", f"{type(err).__name__}: {err}") from err
    bad = [n for n, p in model.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    if bad:
        raise fail(_subject(plugin), "give finite gradients under bfloat16 autocast", f"NaN or infinite gradients in {', '.join(bad[:5])}")


def check_deterministic(plugin: Any, grid: BEVGrid | None = None) -> None:
    """The same seed gives the same initial weights, and the same input the same logits."""
    grid = _grid(plugin, grid)
    a, b = _make(plugin, grid, seed=0).eval(), _make(plugin, grid, seed=0).eval()
    sa, sb = a.state_dict(), b.state_dict()
    differing = [k for k in sa if k not in sb or not torch.equal(sa[k], sb[k])]
    if differing or set(sa) != set(sb):
        raise fail(_subject(plugin), "initialise identically under the same torch.manual_seed", f"different {', '.join(differing[:5]) or 'state_dict keys'}")
    inputs = _default_inputs(a)
    with torch.no_grad():
        outs = [_run(plugin, a, inputs, "seeded inputs"), _run(plugin, a, inputs, "seeded inputs"), _run(plugin, b, inputs, "seeded inputs")]
    if not (_close(outs[0], outs[1]) and _close(outs[0], outs[2])):
        worst = max(((outs[0] - o).abs().max() for o in outs[1:]), default=torch.tensor(0.0))
        raise fail(_subject(plugin), "return the same logits for the same input and seed (in eval mode)", f"a largest difference of {float(worst):.3g}")


def check_gradient_flow(plugin: Any, grid: BEVGrid | None = None) -> None:
    """A random linear loss on the logits gives finite, non-zero gradients to every trainable parameter.

    Parameters matching the class's ``unused_parameters`` patterns are exempt (documented above).
    """
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).train()
    params = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not params:
        return  # nothing to train: the contract is about trainable parts only
    out = _run(plugin, model, _default_inputs(model), "a training batch")
    if not out.requires_grad:
        raise fail(_subject(plugin), "return logits that depend on its parameters (requires_grad)", "an output without a gradient")
    # Random weights, not out.sum(): a normalisation layer makes the plain sum constant.
    weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=out.dtype).to(out.device)
    try:
        (out * weights).sum().backward()
    except Exception as err:
        raise fail(_subject(plugin), "support loss.backward()", f"{type(err).__name__}: {err}") from err
    exempt_patterns = tuple(getattr(plugin_class(plugin) or model, "unused_parameters", ()))
    exempt = {n for n, _ in params if any(fnmatch.fnmatchcase(n, pat) for pat in exempt_patterns)}
    bad = [n for n, p in params if p.grad is not None and not torch.isfinite(p.grad).all()]
    if bad:
        raise fail(_subject(plugin), "give finite gradients", f"NaN or infinite gradients in {', '.join(bad[:5])}")
    dead = [n for n, p in params if n not in exempt and (p.grad is None or not bool((p.grad != 0).any()))]
    if dead:
        share = f"{len(dead)} of {len(params)} trainable parameter tensors ({100 * len(dead) / len(params):.0f}%)"
        note = f", {len(exempt)} exempt by unused_parameters" if exempt else ""
        raise fail(
            _subject(plugin),
            "give a non-zero gradient to every trainable parameter (declare legitimately unused ones in unused_parameters)",
            f"{share} without gradient{note}: {', '.join(dead[:5])}",
        )


def check_state_dict_round_trip(plugin: Any, grid: BEVGrid | None = None) -> None:
    """``state_dict`` saved with ``torch.save`` and loaded (``weights_only=True``) into a fresh instance reproduces the logits."""
    grid = _grid(plugin, grid)
    a, b = _make(plugin, grid, seed=0).eval(), _make(plugin, grid, seed=1).eval()
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    try:
        state = torch.load(buf, weights_only=True)
        b.load_state_dict(state)
    except Exception as err:
        raise fail(_subject(plugin), "load its own state_dict (torch.load weights_only=True) into a new instance", f"{type(err).__name__}: {err}") from err
    inputs = _default_inputs(a)
    with torch.no_grad():
        oa, ob = _run(plugin, a, inputs, "seeded inputs"), _run(plugin, b, inputs, "seeded inputs")
    if not _close(oa, ob):
        raise fail(_subject(plugin), "give identical logits after load_state_dict into a new instance", _max_diff(oa, ob))


def check_refuses_bad_input(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Wrong rank, mismatched camera counts, integer images, a size off the stride: each a vrkit ShapeError."""
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    stride = _stride(model)
    images, K, E = _default_inputs(model)
    cases: list[tuple[str, Callable[[], tuple]]] = [
        ("images without the batch dimension", lambda: (images[0], K, E)),
        ("intrinsics for fewer cameras than images", lambda: (images, K[:, :1], E)),
        ("extrinsics of shape [B, N, 3, 4]", lambda: (images, K, E[..., :3, :])),
        ("uint8 images", lambda: ((images * 255).to(torch.uint8), K, E)),
    ]
    if stride > 1:
        h, w = images.shape[-2:]
        cases.append((f"{w + 1}x{h + 1} images (stride {stride})", lambda: (bev_inputs(2, 2, h + 1, w + 1)[0], K, E)))
    for what, make in cases:
        args = make()
        try:
            with torch.no_grad():
                out = model(*args)
        except ShapeError:
            continue
        except Exception as err:
            raise fail(_subject(plugin), f"refuse {what} with vrkit.errors.ShapeError", f"{type(err).__name__}: {err}") from err
        found = f"it returned shape {list(out.shape)}" if isinstance(out, torch.Tensor) else "no error"
        raise fail(_subject(plugin), f"refuse {what} with vrkit.errors.ShapeError", found)


def check_uses_extrinsics(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Each part of the extrinsics counts on its own: turning the cameras by 30 degrees in place
    changes the logits, and so does moving them 2 m sideways without turning them."""
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    images, K, E = _default_inputs(model)
    turned, moved = E.clone(), E.clone()
    R = rotation_z(torch.tensor(math.radians(30.0), dtype=E.dtype))
    turned[..., :3, :3] = R @ E[..., :3, :3]
    moved[..., :3, 3] = E[..., :3, 3] + torch.tensor([0.0, 2.0, 0.0], dtype=E.dtype)
    with torch.no_grad():
        a = _run(plugin, model, (images, K, E), "seeded inputs")
        b = _run(plugin, model, (images, K, turned), "turned cameras")
        c = _run(plugin, model, (images, K, moved), "moved cameras")
    if not _differs(a, b):
        raise fail(_subject(plugin), "use the rotation of the extrinsics (cameras turned 30 deg in place change the logits)", "identical logits")
    if not _differs(a, c):
        raise fail(_subject(plugin), "use the translation of the extrinsics (cameras moved 2 m sideways, not turned, change the logits)", "identical logits")


def check_uses_intrinsics(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Scaling the focal lengths by 1.5 changes the logits."""
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    images, K, E = _default_inputs(model)
    zoomed = K.clone()
    zoomed[..., 0, 0] *= 1.5
    zoomed[..., 1, 1] *= 1.5
    with torch.no_grad():
        a, b = _run(plugin, model, (images, K, E), "seeded inputs"), _run(plugin, model, (images, zoomed, E), "zoomed intrinsics")
    if not _differs(a, b):
        raise fail(_subject(plugin), "use the intrinsics (focal lengths x1.5 change the logits)", "identical logits")


def check_uses_images(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Different image content changes the logits."""
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    images, K, E = _default_inputs(model)
    other = _default_inputs(model, seed=7)[0]
    with torch.no_grad():
        a, b = _run(plugin, model, (images, K, E), "seeded inputs"), _run(plugin, model, (other, K, E), "other images")
    if not _differs(a, b):
        raise fail(_subject(plugin), "use the images (different images change the logits)", "identical logits")


def check_uses_every_camera(plugin: Any, grid: BEVGrid | None = None) -> None:
    """Each camera's image reaches the logits: changing one camera's image alone changes them.

    :func:`check_uses_images` and the extrinsics checks change every camera at once, so a model
    that reads only the first camera passed them. A model single-camera by design declares this
    check in ``expected_failed_checks``."""
    grid = _grid(plugin, grid)
    model = _make(plugin, grid).eval()
    images, K, E = _default_inputs(model)
    other = _default_inputs(model, seed=7)[0]
    with torch.no_grad():
        base = _run(plugin, model, (images, K, E), "seeded inputs")
        for k in range(images.shape[1]):
            changed = images.clone()
            changed[:, k] = other[:, k]
            if not _differs(base, _run(plugin, model, (changed, K, E), f"camera {k}'s image changed")):
                raise fail(_subject(plugin), f"use every camera's image (changing camera {k}'s alone changes the logits)",
                           "identical logits")


BEV_CHECKS: tuple[Check, ...] = tuple(
    Check(f.__name__, f, "bev_models")
    for f in (
        check_output_shape,
        check_output_dtype,
        check_image_sizes,
        check_device,
        check_follows_dtype,
        check_mixed_precision,
        check_deterministic,
        check_gradient_flow,
        check_state_dict_round_trip,
        check_refuses_bad_input,
        check_uses_extrinsics,
        check_uses_intrinsics,
        check_uses_images,
        check_uses_every_camera,
    )
)


def check_bev_model(factory: Any, *, grid: BEVGrid | None = None) -> None:
    """Run every BEV-model check on ``factory``; raise :class:`ConformanceError` on the first failure.

    Args:
        factory: a :class:`~vrkit.interfaces.BEVModel` subclass (built with its
            ``example_options()``) or a callable ``factory(grid=grid)`` returning an instance.
        grid: the grid to test on (default: ``example_options()["grid"]`` or :data:`DEFAULT_GRID`).

    Example:
        >>> from vrkit.testing import BoringBEVModel
        >>> check_bev_model(BoringBEVModel)
    """
    for check in BEV_CHECKS:
        check.func(factory, grid=grid)
