"""Training checkpoints: atomic writes, RNG state capture, and finding the latest one to resume from.

A training checkpoint is a ``torch.save`` dict that ``torch.load(..., weights_only=True)`` reads back: the model
``state_dict`` (never with DDP's ``module.`` prefix), optimiser, scheduler and grad-scaler states, the step
counters and data position, the RNG states (as tensors / plain ints) and the resolved config.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "CHECKPOINT_VERSION",
    "atomic_torch_save",
    "load_checkpoint",
    "latest_checkpoint",
    "capture_rng_state",
    "restore_rng_state",
    "strip_module_prefix",
]

CHECKPOINT_VERSION = 1


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` to ``path`` through a temporary file and ``os.replace`` (never a half-written file).

    Args:
        obj: anything ``torch.save`` accepts.
        path: destination; its folder is created.

    Returns:
        The destination path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Reads a training checkpoint with ``weights_only=True``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not a training checkpoint of this version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: file not found: {path}")
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("kind") != "fmd-train" or "model" not in ckpt:
        raise ValueError(f"checkpoint: {path} is not an fmd training checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint: {path} has version {ckpt.get('version')}, expected {CHECKPOINT_VERSION}")
    return ckpt


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The checkpoint ``--resume`` continues from: ``OUT/checkpoints/last.pt`` if it exists, else None."""
    path = Path(out_dir) / "checkpoints" / "last.pt"
    return path if path.is_file() else None


def capture_rng_state() -> dict[str, Any]:
    """The torch, CUDA, numpy and Python RNG states in a ``weights_only``-loadable form."""
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": _python_state_to_plain(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def _python_state_to_plain(state: tuple) -> list:
    version, internal, gauss = state
    return [version, list(internal), gauss]


def strip_module_prefix(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Removes a leading ``module.`` (DistributedDataParallel / DataParallel) from every key."""
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state_dict.items()}
