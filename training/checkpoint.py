"""
Checkpoints as safetensors: tensors plus JSON metadata, never pickles.

Layout: ``actor.*`` and ``critic.*`` are module parameters; ``optim.<name>.<i>.<key>`` the
flattened Adam state; metadata ``config`` (TrainConfig as JSON), ``task``, ``counters`` and
``rng`` (numpy bit-generator state). Files are written to a temporary name and renamed, so a
reader never sees a half-written checkpoint. Reading (``read_numpy``) needs no torch, so
the policy node's CPU inference stays free of it; torch is imported only where tensors are.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from typing import TYPE_CHECKING

import numpy as np
from safetensors import SafetensorError, safe_open

if TYPE_CHECKING:
    import torch


class CheckpointError(Exception):
    """A checkpoint that is missing, unreadable or does not fit the model."""


def _optimizer_tensors(name: str, optimizer: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    import torch
    out = {}
    for i, state in optimizer.state_dict()['state'].items():
        for key, value in state.items():
            out[f'optim.{name}.{i}.{key}'] = torch.as_tensor(value).detach().cpu().contiguous()
    return out


def _load_optimizer(name: str, optimizer: torch.optim.Optimizer, tensors) -> None:
    prefix = f'optim.{name}.'
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith(prefix):
            index, field = key[len(prefix):].split('.', 1)
            state.setdefault(int(index), {})[field] = value
    if state:
        saved = optimizer.state_dict()
        saved['state'] = state
        optimizer.load_state_dict(saved)


def save(path: str | Path, modules: dict[str, torch.nn.Module],
         optimizers: dict[str, torch.optim.Optimizer], metadata: dict) -> None:
    from safetensors.torch import save_file
    tensors = {}
    for name, module in modules.items():
        for key, value in module.state_dict().items():
            tensors[f'{name}.{key}'] = value.detach().cpu().contiguous()
    for name, optimizer in optimizers.items():
        tensors.update(_optimizer_tensors(name, optimizer))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + '.tmp')
    save_file(tensors, str(tmp), metadata={k: json.dumps(v) for k, v in metadata.items()})
    with open(tmp, 'rb') as f:
        os.fsync(f.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def _read(path: str | Path, framework: str) -> tuple[dict, dict]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f'checkpoint {path} does not exist')
    try:
        with safe_open(str(path), framework) as f:
            raw = f.metadata() or {}
            tensors = {key: f.get_tensor(key) for key in f.keys()}
        metadata = {k: json.loads(v) for k, v in raw.items()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f'checkpoint {path} is not a readable safetensors file: {exc}')
    return tensors, metadata


def read(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """Tensors and decoded metadata of a checkpoint, or CheckpointError saying why not."""
    return _read(path, 'pt')


def read_numpy(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """``read`` with numpy arrays instead of tensors: no torch needed."""
    return _read(path, 'np')


def load_into(tensors: dict[str, torch.Tensor], modules: dict[str, torch.nn.Module],
              optimizers: dict[str, torch.optim.Optimizer] | None = None) -> None:
    for name, module in modules.items():
        prefix = name + '.'
        state = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        try:
            module.load_state_dict(state)
        except RuntimeError as exc:
            raise CheckpointError(f'checkpoint does not fit the {name}: {exc}') from None
    for name, optimizer in (optimizers or {}).items():
        _load_optimizer(name, optimizer, tensors)


def export_weights(src: str | Path, dst: str | Path) -> None:
    """
    Copy a checkpoint without its optimizer state: the networks and metadata only.

    This is what ships inside the package: a third of the size, and all that inference or
    a warm start needs.
    """
    from safetensors.torch import save_file
    tensors, metadata = read(src)
    kept = {k: v.contiguous() for k, v in tensors.items() if not k.startswith('optim.')}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + '.tmp')
    save_file(kept, str(tmp), metadata={k: json.dumps(v) for k, v in metadata.items()})
    os.chmod(tmp, 0o644)
    os.replace(tmp, dst)
