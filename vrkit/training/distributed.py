"""How many processes a ``trainer:`` block trains in, and each process's share of the batch.

A recipe's ``train.batch_size`` is the global batch: with ``trainer.devices: 4`` and
``strategy: ddp`` each of the four processes loads a quarter of it, so one optimisation step
sees the same number of samples as in one process, and the learning rate keeps its meaning.
Lightning itself leaves the batch to the data loader, hence this module.

Example:
    >>> processes({"accelerator": "cpu", "devices": 2, "strategy": "ddp"})
    2
    >>> processes({"devices": [0, 1, 2, 3], "num_nodes": 2})
    8
    >>> per_rank_batch(8, {"accelerator": "cpu", "devices": 2, "strategy": "ddp"})
    4
"""

from __future__ import annotations

import os
from typing import Any, Mapping

from vrkit.errors import ConfigError

__all__ = ["processes", "per_rank_batch", "SINGLE_PROCESS_STRATEGIES"]

#: Strategies that never start more than one process, whatever ``devices`` says.
SINGLE_PROCESS_STRATEGIES = ("single_device", "dp")


def _device_count(devices: Any, accelerator: str) -> int:
    if isinstance(devices, (list, tuple)):
        return len(devices)
    if isinstance(devices, str) and "," in devices:  # Lightning's "0,1" form
        return len([d for d in devices.split(",") if d.strip()])
    if devices in (None, "auto", -1, "-1"):
        if accelerator == "cpu":
            # Lightning's CPU accelerator: "auto" is one process, -1 one per core.
            return 1 if devices in (None, "auto") else (os.cpu_count() or 1)
        import torch

        gpus = torch.cuda.device_count() if accelerator in ("auto", "gpu", "cuda") else 0
        return max(1, gpus)
    return max(1, int(devices))


def processes(trainer: Mapping[str, Any]) -> int:
    """The training processes a Lightning ``Trainer(**trainer)`` starts: devices per node times nodes."""
    accelerator = str(trainer.get("accelerator", "auto")).lower()
    strategy = trainer.get("strategy", "auto")
    if isinstance(strategy, str) and strategy in SINGLE_PROCESS_STRATEGIES:
        return 1
    return _device_count(trainer.get("devices", "auto"), accelerator) * max(1, int(trainer.get("num_nodes", 1) or 1))


def per_rank_batch(batch_size: int, trainer: Mapping[str, Any], key: str = "train.batch_size") -> int:
    """Each process's share of the global ``batch_size``; a batch the processes do not divide is refused.

    Raises:
        ConfigError: naming ``key`` and the process count.
    """
    n = processes(trainer)
    if batch_size % n:
        raise ConfigError(f"{batch_size} is the global batch and must divide evenly among the {n} training processes "
                          f"(trainer.devices x trainer.num_nodes); use a multiple of {n}", key=key)
    return batch_size // n
