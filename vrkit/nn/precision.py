"""``trainer.precision: auto``: the precision BEV models train in, chosen for the device.

bfloat16 mixed precision (Lightning's ``bf16-mixed``: float32 weights, bfloat16 convolutions and
products under autocast) pays only where the hardware computes bfloat16 natively: CUDA GPUs from
Ampere on, and CPUs with AMX or AVX512-BF16. There a BEV training step is much faster (the compact
LSS of pitch_sweep: 1.5x on a two-core Sapphire Rapids, ``benchmarks/bench_training_step.py``);
elsewhere bfloat16 is emulated and slower than float32, so ``auto`` falls back to ``32-true``.
"""

from __future__ import annotations

import torch

AUTO = "auto"


def native_bf16(accelerator: object = "auto") -> bool:
    """Whether the device Lightning would pick for ``accelerator`` computes bfloat16 natively."""
    acc = str(accelerator).lower()
    if acc in ("gpu", "cuda", "auto") and torch.cuda.is_available():
        return bool(torch.cuda.is_bf16_supported())
    if acc in ("cpu", "auto"):
        # Private probes, so looked up defensively: a torch without them gets float32.
        probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
        return any(bool(probe()) for probe in probes if probe is not None)
    return False  # mps, tpu, ...: keep float32


def auto_precision(accelerator: object = "auto") -> str:
    """What ``precision: auto`` trains BEV models in on this machine: ``bf16-mixed`` or ``32-true``."""
    return "bf16-mixed" if native_bf16(accelerator) else "32-true"


def resolve_precision(trainer: dict, model_cls: type | None = None) -> tuple[dict, dict]:
    """``(BEV training options, view-synthesizer fit options)`` of a recipe's trainer block.

    Only ``precision: auto`` differs between the two: BEV training gets :func:`auto_precision`,
    synthesizer fits get ``32-true``, because their geometry (projecting a mesh to pixel
    coordinates under autocast) would lose a pixel's worth of precision in bfloat16. A BEV model
    class with ``mixed_precision = False`` (:class:`vrkit.BEVModel`) gets ``32-true`` under ``auto``
    too. An explicit precision applies to both, as Lightning's own argument does.
    """
    if str(trainer.get("precision")) != AUTO:
        return dict(trainer), dict(trainer)
    bev = auto_precision(trainer.get("accelerator", "auto")) if getattr(model_cls, "mixed_precision", True) else "32-true"
    return {**trainer, "precision": bev}, {**trainer, "precision": "32-true"}
