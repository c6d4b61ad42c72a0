"""Everything a killed run needs to continue exactly: one safetensors file, no pickles.

A nested state (dicts, lists, numbers, strings, tensors, NumPy arrays) is split into a flat
name -> tensor mapping and a JSON skeleton that refers to the tensors by name, so that
optimiser states, RNG states and buffers load without executing anything from the file.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fastadapt_ros.checkpoint import CheckpointError, read_safetensors, write_safetensors_atomically

FORMAT = "fastadapt_ros.training_state"
FORMAT_VERSION = 1
_TENSOR, _ARRAY, _TUPLE = "__tensor__", "__ndarray__", "__tuple__"


def _flatten(value, name: str, tensors: dict[str, torch.Tensor]):
    if isinstance(value, torch.Tensor):
        tensors[name] = value.detach().contiguous().cpu()
        return {_TENSOR: name}
    if isinstance(value, np.ndarray):
        tensors[name] = torch.from_numpy(np.ascontiguousarray(value))
        return {_ARRAY: name}
    if isinstance(value, dict):
        return {"__dict__": [[_flatten(k, f"{name}.k{i}", tensors), _flatten(v, f"{name}.{i}", tensors)]
                             for i, (k, v) in enumerate(value.items())]}
    if isinstance(value, tuple):
        return {_TUPLE: [_flatten(v, f"{name}.{i}", tensors) for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_flatten(v, f"{name}.{i}", tensors) for i, v in enumerate(value)]
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"cannot store a {type(value).__name__} in a training state ({name})")


def _restore(skeleton, tensors: dict[str, torch.Tensor]):
    if isinstance(skeleton, list):
        return [_restore(v, tensors) for v in skeleton]
    if isinstance(skeleton, dict):
        if _TENSOR in skeleton:
            return tensors[skeleton[_TENSOR]]
        if _ARRAY in skeleton:
            return tensors[skeleton[_ARRAY]].numpy()
        if _TUPLE in skeleton:
            return tuple(_restore(v, tensors) for v in skeleton[_TUPLE])
        return {_restore(k, tensors): _restore(v, tensors) for k, v in skeleton["__dict__"]}
    return skeleton


def load_optimiser_state(optimiser: torch.optim.Optimizer, state: dict) -> None:
    """Load an optimiser's moments and step counts but keep its hyperparameters (lr, eps, ...):
    they come from the run's config, so that ``--resume --set ppo.lr=...`` takes effect, where
    torch's ``load_state_dict`` would put the saved ones back."""
    hyperparameters = [{k: v for k, v in group.items() if k != "params"} for group in optimiser.param_groups]
    optimiser.load_state_dict(state)
    for group, kept in zip(optimiser.param_groups, hyperparameters):
        group.update(kept)


def save_training_state(path, state: dict[str, Any]) -> Path:
    tensors: dict[str, torch.Tensor] = {}
    skeleton = _flatten(state, "s", tensors)
    header = {"format": FORMAT, "format_version": FORMAT_VERSION, "state": skeleton}
    return write_safetensors_atomically(path, tensors, {"training_state": json.dumps(header)})


def saved_counters(path) -> dict[str, Any]:
    """The plain top-level values of a training state (``iteration``, ``frames``, ``wall_s``, ...),
    read from its header alone: a look at how far a run got that loads none of its tensors (a
    cheetah CAVIA run's state holds gigabytes)."""
    header = _read_header(Path(path))
    return {k: v for k, v in header["state"]["__dict__"] if isinstance(k, str) and isinstance(v, (int, float, str))}


def _read_header(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"{path}: no training state to resume from")
    try:
        header = json.loads(read_safetensors(path, with_tensors=False)[0]["training_state"])
    except Exception as e:  # a damaged file: say so rather than resume from garbage
        raise CheckpointError(f"{path}: not a readable training state: {e}") from e
    if header.get("format") != FORMAT or header.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: not a version {FORMAT_VERSION} {FORMAT} file")
    return header


def load_training_state(path) -> dict[str, Any]:
    path = Path(path)
    header = _read_header(path)
    try:
        tensors = read_safetensors(path)[1]
    except Exception as e:
        raise CheckpointError(f"{path}: not a readable training state: {e}") from e
    return _restore(header["state"], tensors)
