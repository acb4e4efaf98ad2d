"""Loading trained weights into a BEV model from the files users bring.

Three formats are read, all with ``torch.load(weights_only=True)`` (no pickled code runs):

- vrkit's ``model.pt`` (a train stage's output): ``{"state_dict", "vrkit_model": {"name", ...}}``;
- a Lightning checkpoint of a :class:`~vrkit.training.BEVTask` (``.ckpt``): its ``state_dict``
  keys carry the task's ``model.`` prefix;
- a plain state dict of the model.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from vrkit.errors import DataError

__all__ = ["load_weights", "read_state_dict"]

#: The attribute under which BEVTask holds its model (the prefix of a Lightning checkpoint's keys).
_TASK_PREFIX = "model."


def read_state_dict(path: str | Path, *, mmap: bool = False) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``(state_dict, vrkit_model metadata or {})`` of a weights file in any of the module's formats.

    Args:
        path: the weights file.
        mmap: map the tensors instead of reading them (for checking a file without loading it;
            only files in torch's zip format can be mapped, older ones are read whole).

    Raises:
        DataError: the file is missing, not torch weights (a text file, a truncated file), needs
            code other than tensors to load (refused, never run), or holds no tensors.
    """
    path = Path(path)
    try:
        blob = torch.load(path, weights_only=True, map_location="cpu", mmap=mmap and zipfile.is_zipfile(path))
    except FileNotFoundError:
        raise DataError(f"{path}: checkpoint not found") from None
    except Exception as err:  # one line, not a traceback
        text = str(err)
        # The weights-only unpickler names the class or function a pickle would have called.
        name = re.search(r"GLOBAL ([\w.]+)", text) if isinstance(err, pickle.UnpicklingError) else None
        if name:
            raise DataError(f"{path}: unsafe checkpoint: loading it would run code (it pickles {name.group(1)}); vrkit "
                            "loads only tensors (torch.load with weights_only=True), so save the model's state_dict "
                            "instead") from None
        # torch's zip reader says what is wrong (a truncated file); a text file only gives a KeyError.
        detail = f" ({_first_sentence(text)})" if isinstance(err, RuntimeError) and text.strip() else ""
        raise DataError(f"{path}: not a torch weights file{detail}; expected a file written by torch.save") from None
    meta: dict[str, Any] = {}
    if isinstance(blob, Mapping) and isinstance(blob.get("state_dict"), Mapping):
        meta = dict(blob.get("vrkit_model") or {})
        state = dict(blob["state_dict"])
        if "vrkit_model" not in blob and state and all(k.startswith(_TASK_PREFIX) for k in state):
            state = {k[len(_TASK_PREFIX):]: v for k, v in state.items()}
    elif isinstance(blob, Mapping):
        state = dict(blob)
    else:
        raise DataError(f"{path}: expected a state dict or a checkpoint with a 'state_dict', got {type(blob).__name__}")
    if not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DataError(f"{path}: holds no model weights (a mapping of parameter names to tensors)")
    return state, meta


def load_weights(model: nn.Module, path: str | Path, *, expected: str | None = None) -> nn.Module:
    """Load the weights of ``path`` into ``model`` (strictly: every key and shape must match).

    Args:
        model: the model, built with the options the weights were trained with.
        path: a vrkit ``model.pt``, a Lightning ``.ckpt`` of a BEVTask, or a plain state dict.
        expected: the registered model name; a vrkit ``model.pt`` of another model is refused.

    Raises:
        DataError: one line naming the file and what does not fit (missing or unexpected
            parameters, a shape mismatch, another model's weights).
    """
    state, meta = read_state_dict(path)
    if expected is not None and meta.get("name") not in (None, expected):
        raise DataError(f"{path}: weights of model {meta['name']!r}, but the recipe's model is {expected!r}")
    convert = getattr(model, "convert_state_dict", None)
    if convert is not None:
        state = convert(state)
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (first {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (first {unexpected[0]})")
        raise DataError(f"{path}: parameters do not fit {type(model).__name__} with these options: {'; '.join(parts)}{_fit_hint(model, state)}")
    for k, v in own.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise DataError(f"{path}: parameter {k} has shape {list(state[k].shape)}, the model expects {list(v.shape)} "
                            f"(were the model options different?){_fit_hint(model, state)}")
    try:
        model.load_state_dict(state)
    except DataError as err:  # a model's own consistency check (e.g. the grid a checkpoint was trained on)
        raise DataError(f"{path}: {err}") from None
    return model


def _first_sentence(text: str) -> str:
    return " ".join(text.split()).split(". ")[0][:160]


def _fit_hint(model: nn.Module, state: Mapping[str, Any]) -> str:
    """``"; options that would fit: {...}"`` when the model can tell which of its variants made ``state``."""
    guess = getattr(type(model), "options_for_weights", None)
    options = guess(state) if guess is not None else None
    if not options:
        return ""
    current = getattr(model, "options", {}) or {}
    if all(_plain(current.get(k)) == _plain(v) for k, v in options.items()):
        return ""  # the right variant, other sizes: the shapes say what differs
    return f"; these weights fit model options {options}"


def _plain(value: Any) -> Any:
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value
