"""Training checkpoints: atomic writes, RNG state capture, and finding the latest one to resume from.

``OUT/checkpoints/last.pt`` is the checkpoint ``--resume`` continues from; every time it is replaced, the one it
replaces is kept as ``OUT/checkpoints/last.prev.pt`` (:func:`save_training_checkpoint`), so a ``last.pt`` that is
corrupted later (a full disk, a copy gone wrong) costs one checkpoint interval, not the run:
:func:`load_latest_checkpoint` falls back to ``last.prev.pt`` with a warning.

A training checkpoint is a ``torch.save`` dict that ``torch.load(..., weights_only=True)`` reads back: the model
``state_dict`` (never with DDP's ``module.`` prefix), optimiser, scheduler and grad-scaler states, the step
counters and data position, the RNG states (as tensors / plain ints) and the resolved config.
"""

from __future__ import annotations

import logging
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fmnet.checkpoint import (TRAINING_LAST_NAME, TRAINING_PREVIOUS_NAME, TRAINING_VERSION, latest_training_checkpoint,
                              read_training_checkpoint)

__all__ = [
    "CHECKPOINT_VERSION",
    "atomic_torch_save",
    "save_training_checkpoint",
    "load_checkpoint",
    "latest_checkpoint",
    "load_latest_checkpoint",
    "capture_rng_state",
    "restore_rng_state",
    "strip_module_prefix",
]

# Reading a training checkpoint lives with the model loading (fmnet.checkpoint), which needs it without fmnet.train.
CHECKPOINT_VERSION = TRAINING_VERSION
LAST_NAME = TRAINING_LAST_NAME
PREVIOUS_NAME = TRAINING_PREVIOUS_NAME
load_checkpoint = read_training_checkpoint
latest_checkpoint = latest_training_checkpoint

log = logging.getLogger(__name__)


def _save_synced(obj: Any, path: Path) -> None:
    """``torch.save`` to ``path`` and fsync it (the file is complete on disk when this returns)."""
    with open(path, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())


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
        _save_synced(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def save_training_checkpoint(obj: Any, path: str | Path) -> Path:
    """:func:`atomic_torch_save` that keeps the file it replaces as ``last.prev.pt`` beside it.

    The new checkpoint is written completely (temporary file, fsync) before anything is renamed; the old
    ``path`` is then hard-linked (or copied) to ``last.prev.pt`` and the new file renamed over ``path``, so at
    every moment ``path`` is either the old or the new complete checkpoint.

    Args:
        obj: the checkpoint dict.
        path: ``OUT/checkpoints/last.pt``.

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    prev = path.with_name(PREVIOUS_NAME)
    prev_tmp = path.with_name(f".{PREVIOUS_NAME}.tmp{os.getpid()}")
    try:
        _save_synced(obj, tmp)
        if path.is_file():
            if prev_tmp.exists():
                prev_tmp.unlink()
            try:
                os.link(path, prev_tmp)
            except OSError:  # no hard links on this file system
                shutil.copyfile(path, prev_tmp)
            os.replace(prev_tmp, prev)
        os.replace(tmp, path)
    finally:
        for t in (tmp, prev_tmp):
            if t.exists():
                t.unlink()
    return path


def load_latest_checkpoint(out_dir: str | Path, map_location: str | torch.device = "cpu"
                           ) -> tuple[Path, dict[str, Any]]:
    """Reads the checkpoint to resume from: ``last.pt``, or ``last.prev.pt`` (with a warning) when ``last.pt``
    is missing or unreadable.

    Returns:
        ``(path, checkpoint)``.

    Raises:
        FileNotFoundError: the run folder has neither file.
        ValueError: neither file is a readable training checkpoint (the message names both and why).
    """
    folder = Path(out_dir) / "checkpoints"
    errors = []
    for name in (LAST_NAME, PREVIOUS_NAME):
        path = folder / name
        if not path.is_file():
            continue
        try:
            ckpt = load_checkpoint(path, map_location=map_location)
        except ValueError as exc:
            errors.append(str(exc))
            continue
        if errors:
            log.warning("%s; resuming from the previous checkpoint %s (step %s) instead", errors[0], path,
                        ckpt.get("step"))
        return path, ckpt
    if not errors:
        raise FileNotFoundError(f"{Path(out_dir)} has no training checkpoint ({folder / LAST_NAME})")
    raise ValueError(f"no readable training checkpoint in {folder}: " + "; ".join(errors))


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
