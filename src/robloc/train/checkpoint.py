"""Training checkpoints: model, optimiser, step and random state in one safetensors file, written atomically.

No pickle: tensors go in the file's tensor table, everything else (step, optimiser hyper-parameters, config)
in its JSON metadata.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import nn

from robloc.errors import InputError
from robloc.fileio import atomic_path

CHECKPOINT_FORMAT = "robloc-checkpoint"


def save_checkpoint(
    path: str | Path, model: nn.Module, optimizer: torch.optim.Optimizer, step: int, extra: dict[str, Any]
) -> None:
    module = model.module if hasattr(model, "module") else model
    tensors = {f"model/{k}": v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    opt = optimizer.state_dict()
    for index, state in opt["state"].items():
        for name, value in state.items():
            if torch.is_tensor(value):
                tensors[f"optim/{index}/{name}"] = value.detach().cpu().contiguous()
    tensors["rng/torch"] = torch.get_rng_state()
    meta = {
        "format": CHECKPOINT_FORMAT,
        "step": step,
        "param_groups": opt["param_groups"],
        "extra": extra,
    }
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"robloc": json.dumps(meta)})


def load_checkpoint(path: str | Path, model: nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore model, optimiser and random state; returns the metadata (``step``, ``extra``)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no checkpoint at {path}: nothing to resume")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads((f.metadata() or {}).get("robloc", "null"))
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no __iter__)
    except (SafetensorError, OSError, ValueError, json.JSONDecodeError) as e:
        raise InputError(f"checkpoint {path} is corrupt ({e}); delete it to start again") from None
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path} is not a robloc training checkpoint")
    module = model.module if hasattr(model, "module") else model
    state = {k[len("model/") :]: v for k, v in tensors.items() if k.startswith("model/")}
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        raise InputError(f"checkpoint {path} does not fit this model ({str(e).splitlines()[0]})") from None
    opt_state: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("optim/"):
            _, index, name = k.split("/", 2)
            opt_state.setdefault(int(index), {})[name] = v
    optimizer.load_state_dict({"state": opt_state, "param_groups": meta["param_groups"]})
    torch.set_rng_state(tensors["rng/torch"])
    return meta
