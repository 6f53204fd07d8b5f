"""The model of the pipeline: loading any checkpoint kind, and the image size it was trained at.

The network's flow search ranges are in pixels, so the pipeline runs it at about its training resolution's pixel
count unless told otherwise; that size is read from the weights' records.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from fmnet.io import parse_size

__all__ = ["network_size_for", "load_model"]


def _size_from(value) -> tuple[int, int] | None:
    if isinstance(value, str):
        try:
            return parse_size(value)
        except ValueError:
            return None
    if isinstance(value, (list, tuple)) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value):
        return int(value[0]), int(value[1])
    return None


def _size_in(d) -> tuple[int, int] | None:
    """``size``/``train_size``/``image_size`` of a dict, or of its ``data`` / ``train`` / ``config`` sub-dicts."""
    if not isinstance(d, dict):
        return None
    for key in ("size", "train_size", "image_size"):
        size = _size_from(d.get(key))
        if size is not None:
            return size
    for key in ("data", "train", "config"):
        size = _size_in(d.get(key)) if isinstance(d.get(key), dict) else None
        if size is not None:
            return size
    return None


def _weights_file(weights: str | Path | None) -> Path:
    import fmnet

    path = Path(weights) if weights is not None else fmnet.DEFAULT_WEIGHTS
    if path.is_dir():  # a training run folder, as `fmd eval --weights` takes
        best = path / "checkpoints" / "best.pt"
        path = best if best.is_file() else path / "checkpoints" / "last.pt"
    return path


def network_size_for(weights: str | Path | None) -> tuple[int, int] | None:
    """The ``(W, H)`` a checkpoint was trained at, or ``None`` when nothing records it.

    Looked up in the ``.json`` record that ``fmd train --export`` writes beside the weights
    (``config.data.size``), in the checkpoint's ``extra`` (``size``, ``train_size`` or ``image_size``) and, for a
    training checkpoint or run folder, in its training config.

    Args:
        weights: an ``FMD.save`` file, a training checkpoint, a run folder, or ``None`` for the shipped weights.
    """
    path = _weights_file(weights)
    record = path.with_suffix(".json")
    if record.is_file():
        try:
            size = _size_in(json.loads(record.read_text()).get("config"))
        except (ValueError, AttributeError):
            size = None
        if size is not None:
            return size
    if not path.is_file():
        return None
    from fmnet.checkpoint import torch_load_file

    try:
        ckpt = torch_load_file(path, "weights")
    except ValueError:  # not a checkpoint: the model loader reports it properly
        return None
    if not isinstance(ckpt, dict):
        return None
    return _size_in(ckpt.get("extra")) or _size_in(ckpt.get("config") if ckpt.get("kind") == "fmd-train" else None)


def load_model(weights: str | Path | None, device: str | torch.device = "cpu"):
    """An FMD in eval mode and its training size.

    Args:
        weights: an ``FMD.save`` file, a training checkpoint, a ``fmd train`` run folder (its best checkpoint), or
            ``None`` for the shipped weights (``fmnet.load()``).
        device: where the model goes.

    Returns:
        ``(model, (W, H) or None)``: the :class:`fmnet.FMD` and :func:`network_size_for` ``weights``.

    Raises:
        FileNotFoundError: nothing at ``weights`` (naming it).
        ValueError: a file that is empty, truncated or not an FMD checkpoint (naming it).
    """
    from fmnet.model import load_any_model

    return load_any_model(weights, device=device), network_size_for(weights)
