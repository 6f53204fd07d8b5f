"""Checkpoints of FMD models: state_dict + config dict + format version + optional extra, written atomically.

File layout (a ``torch.save`` of plain containers, readable with ``torch.load(..., weights_only=True)``)::

    {"format": "fmd-checkpoint", "version": 1, "config": FMDConfig.to_dict(),
     "state_dict": {name: tensor}, "dtype": "float32" | "float16", "extra": {...} | None}

``extra`` holds anything the caller wants to keep (metrics, the command line, optimizer state) as long as it is
made of tensors, numbers, strings, lists and dicts. Keys never carry DDP's ``module.`` (or ``torch.compile``'s
``_orig_mod.``) prefix. ``half=True`` stores floating tensors as float16; they load back as float32.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pickle
import tempfile
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["FORMAT", "VERSION", "PARAMETER_FREE_FIELDS", "save_checkpoint", "read_checkpoint", "load_into",
           "config_differences", "unwrap_model", "torch_load_file", "TRAINING_KIND", "TRAINING_VERSION",
           "read_training_checkpoint", "latest_training_checkpoint", "check_device", "check_recorded_sha256"]

FORMAT = "fmd-checkpoint"
VERSION = 1
_PREFIXES = ("module.", "_orig_mod.")
log = logging.getLogger(__name__)
# Config fields that add no parameters: weights trained with one value load into a network with another.
PARAMETER_FREE_FIELDS = ("flow.pose_refine_steps", "flow.pose_max_points", "flow.project_flow",
                         "flow.pose_eval_refine", "flow.pose_passes")


def unwrap_model(model: nn.Module) -> nn.Module:
    """The bare model inside DDP / DataParallel / ``torch.compile`` wrappers."""
    while True:
        inner = getattr(model, "module", None) or getattr(model, "_orig_mod", None)
        if not isinstance(inner, nn.Module):
            return model
        model = inner


def _strip(key: str) -> str:
    changed = True
    while changed:
        changed = False
        for p in _PREFIXES:
            if key.startswith(p):
                key, changed = key[len(p):], True
    return key


def save_checkpoint(model: nn.Module, path: str | os.PathLike, extra: dict | None = None,
                    half: bool = False) -> Path:
    """Write ``model`` (an FMD, possibly DDP-wrapped) to ``path`` atomically (temporary file + ``os.replace``).

    Args:
        model: module with a ``config`` attribute (an :class:`~fmnet.config.FMDConfig`).
        path: destination file; its folder is created if missing.
        extra: optional dict saved alongside (metrics, command, optimizer state...).
        half: store floating tensors as float16 (half the size; loads back as float32).

    Returns:
        The path written.
    """
    bare = unwrap_model(model)
    config = getattr(bare, "config", None)
    if config is None or not hasattr(config, "to_dict"):
        raise ValueError(f"save_checkpoint: model of type {type(bare).__name__} has no FMDConfig 'config'")
    if extra is not None and not isinstance(extra, dict):
        raise ValueError(f"save_checkpoint: extra must be a dict or None, got {type(extra).__name__}")
    state = {}
    for k, v in bare.state_dict().items():
        v = v.detach().cpu()
        if half and v.is_floating_point():
            v = v.half()
        state[_strip(k)] = v.clone()
    payload = {"format": FORMAT, "version": VERSION, "config": config.to_dict(), "state_dict": state,
               "dtype": "float16" if half else "float32", "extra": extra}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def check_device(device: str | torch.device) -> torch.device:
    """The ``torch.device`` of ``device``, checked to exist on this machine before anything is read onto it.

    Without this check, reading a checkpoint onto ``"cuda"`` (``map_location``) on a machine without CUDA fails
    with a long ``RuntimeError`` that reads as if the file were broken.

    Args:
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"``, ``"mps"`` or a ``torch.device``.

    Raises:
        ValueError: not a device name, or a CUDA / MPS device this machine does not have (naming it).
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"device {str(device)!r} is not a torch device; use 'cpu', 'cuda' or 'cuda:N'") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch build has no CUDA" if torch.version.cuda is None else "no CUDA device is visible"
            raise ValueError(f"device {str(device)!r}: CUDA is not available on this machine ({why}, torch "
                             f"{torch.__version__}); use device='cpu'")
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"device {str(device)!r}: this machine has {count} CUDA device(s), "
                             f"cuda:0 to cuda:{count - 1}")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {str(device)!r}: MPS is not available on this machine; use device='cpu'")
    return dev


def check_recorded_sha256(path: str | os.PathLike) -> bool:
    """Check a weights file against the sha256 of the record beside it (``path`` with ``.json``, as
    ``fmd train``'s export writes it for the shipped ``fmnet/weights/fmd_default.pt``).

    Args:
        path: the weights file.

    Returns:
        True when the file matches its record; False when there is no record, or it records no sha256.

    Raises:
        ValueError: the file's sha256 differs from the recorded one (a damaged or replaced file; naming both).
    """
    path = Path(path)
    record_path = path.with_suffix(".json")
    try:
        record = json.loads(record_path.read_text())
    except (OSError, ValueError):
        return False
    expected = record.get("sha256") if isinstance(record, dict) else None
    if not isinstance(expected, str):
        return False
    with open(path, "rb") as fh:
        actual = hashlib.file_digest(fh, "sha256").hexdigest()
    if actual != expected.lower():
        raise ValueError(f"weights {str(path)!r} do not match their record {str(record_path)!r}: sha256 {actual} "
                         f"!= recorded {expected} (the file is damaged or was replaced; reinstall fmd-sfm, or "
                         "re-export it with `fmd train`, which rewrites both)")
    return True


def torch_load_file(path: str | os.PathLike, what: str = "checkpoint",
                    map_location: str | torch.device = "cpu") -> Any:
    """``torch.load(path, weights_only=True)`` with one clear ``ValueError`` for anything that is not a readable
    torch file of plain containers and tensors (empty, truncated, random bytes, a pickle of arbitrary objects).

    torch's own messages for these cases are long and, for a pickle of objects, advise ``weights_only=False``
    (which would run code from the file); this message names the file and what is wrong with it instead.

    Args:
        path: the file.
        what: what the file should be, for the message (``"weights"``, ``"training checkpoint"``).
        map_location: device for the tensors.

    Raises:
        FileNotFoundError: ``path`` does not exist (or is not a file).
        ValueError: the file cannot be read as a torch checkpoint, or ``map_location`` is a device this machine does
            not have (:func:`check_device`).
    """
    if isinstance(map_location, (str, torch.device)):
        check_device(map_location)  # before torch blames the file for a missing device
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {str(path)!r} does not exist" if not path.exists() else
                                f"{what} {str(path)!r} is not a file")
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{what} {str(path)!r} is an empty file (0 bytes), not a checkpoint")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "Detected pickle protocol 4": the error below says it all
            return torch.load(path, map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, EOFError, zipfile.BadZipFile, RuntimeError, ValueError, TypeError, KeyError,
            AttributeError, ImportError, IndexError, UnicodeDecodeError, OSError) as exc:
        if isinstance(exc, OSError) and exc.errno is not None:
            raise  # a real I/O error (permission, disk): the caller reports it as such
        if isinstance(exc, pickle.UnpicklingError) and "Unsupported global" in str(exc):
            why = "it holds Python objects other than tensors and plain containers (not an fmd checkpoint)"
        elif isinstance(exc, (pickle.UnpicklingError, EOFError)) or "zip archive" in str(exc):
            why = "not a torch file, or truncated/corrupted"
        else:
            why = f"{type(exc).__name__}: {str(exc).splitlines()[0][:160] if str(exc) else 'unreadable'}"
        raise ValueError(f"{what} {str(path)!r} ({size} bytes) is not a readable FMD checkpoint: {why}") from None


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and validate a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the checkpoint file.
        map_location: device for the tensors.

    Returns:
        The checkpoint dict, floating tensors converted to float32.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: not an FMD checkpoint, or an unsupported format version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ckpt = torch_load_file(path, "checkpoint", map_location)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path} is not an FMD checkpoint (missing format '{FORMAT}')")
    if ckpt.get("version") != VERSION:
        raise ValueError(f"{path}: checkpoint format version {ckpt.get('version')!r} is not supported "
                         f"(this code reads version {VERSION})")
    for key in ("config", "state_dict"):
        if not isinstance(ckpt.get(key), dict):
            raise ValueError(f"{path}: checkpoint has no '{key}' dict")
    ckpt["state_dict"] = {_strip(k): (v.float() if v.is_floating_point() else v)
                          for k, v in ckpt["state_dict"].items()}
    return ckpt


# Training checkpoints (``fmd train``'s ``OUT/checkpoints/last.pt``, written by fmnet.train.checkpoint): read here so
# that loading a model (fmnet.model.load_any_model) does not need fmnet.train.
TRAINING_KIND = "fmd-train"
TRAINING_VERSION = 1
TRAINING_LAST_NAME = "last.pt"
TRAINING_PREVIOUS_NAME = "last.prev.pt"


def read_training_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Reads a training checkpoint (``kind = "fmd-train"``) with ``weights_only=True``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not a training checkpoint of this version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: file not found: {path}")
    ckpt = torch_load_file(path, "training checkpoint", map_location)
    if not isinstance(ckpt, dict) or ckpt.get("kind") != TRAINING_KIND or "model" not in ckpt:
        raise ValueError(f"checkpoint: {path} is not an fmd training checkpoint")
    if ckpt.get("version") != TRAINING_VERSION:
        raise ValueError(f"checkpoint: {path} has version {ckpt.get('version')}, expected {TRAINING_VERSION}")
    return ckpt


def latest_training_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    """The checkpoint ``--resume`` continues from: ``OUT/checkpoints/last.pt`` if it exists, else
    ``last.prev.pt`` if that exists, else None (no check that the file is readable)."""
    folder = Path(out_dir) / "checkpoints"
    for name in (TRAINING_LAST_NAME, TRAINING_PREVIOUS_NAME):
        if (folder / name).is_file():
            return folder / name
    return None


def config_differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Human-readable differences between two config dicts, e.g. ``["joint: True != False"]``."""
    out = []
    for k in sorted(set(a) | set(b)):
        name = f"{prefix}{k}"
        if k not in a or k not in b:
            left = "<missing>" if k not in a else repr(a[k])
            right = "<missing>" if k not in b else repr(b[k])
            out.append(f"{name}: {left} != {right}")
        elif isinstance(a[k], dict) and isinstance(b[k], dict):
            out += config_differences(a[k], b[k], prefix=f"{name}.")
        elif a[k] != b[k]:
            out.append(f"{name}: {a[k]!r} != {b[k]!r}")
    return out


def load_into(model: nn.Module, checkpoint: str | os.PathLike | dict, strict_config: bool = True,
              ignore_fields: tuple[str, ...] = ()) -> dict:
    """Load a checkpoint's weights into an existing model, with a strict key and shape check.

    Args:
        model: the (possibly wrapped) FMD.
        checkpoint: a path or a dict from :func:`read_checkpoint`.
        strict_config: the checkpoint's config must equal the model's (ignoring the informational ``preset``).
        ignore_fields: dotted config fields allowed to differ (e.g. :data:`PARAMETER_FREE_FIELDS`: the model's
            value is kept); the differences are logged.

    Returns:
        The checkpoint dict (``extra`` etc.).

    Raises:
        ValueError: the configs differ (the message lists each differing field), keys are missing or unexpected,
            or a tensor has the wrong shape.
    """
    ckpt = read_checkpoint(checkpoint) if not isinstance(checkpoint, dict) else checkpoint
    bare = unwrap_model(model)
    if strict_config:
        mine = {k: v for k, v in bare.config.to_dict().items() if k != "preset"}
        # Fill fields added after the checkpoint was written with their defaults (older checkpoints stay
        # loadable as long as those defaults match); unknown fields still raise, naming them.
        theirs_cfg = type(bare.config).from_dict(ckpt["config"]).to_dict()
        theirs = {k: v for k, v in theirs_cfg.items() if k != "preset"}
        diff = config_differences(theirs, mine)
        allowed = [d for d in diff if d.split(":", 1)[0] in ignore_fields]
        if allowed:
            log.info("checkpoint config differs in fields allowed to differ (checkpoint != model, the model's "
                     "kept): %s", "; ".join(allowed))
        diff = [d for d in diff if d not in allowed]
        if diff:
            raise ValueError("checkpoint config differs from the model's (checkpoint != model): " + "; ".join(diff))
    state = ckpt["state_dict"]
    own = bare.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"checkpoint keys do not match the model: missing {missing[:8]}"
                         f"{' ...' if len(missing) > 8 else ''} ({len(missing)}), unexpected {unexpected[:8]}"
                         f"{' ...' if len(unexpected) > 8 else ''} ({len(unexpected)})")
    wrong = [f"{k}: {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in own.items()
             if tuple(state[k].shape) != tuple(v.shape)]
    if wrong:
        raise ValueError("checkpoint tensor shapes do not match the model (checkpoint != model): " +
                         "; ".join(wrong[:8]))
    bare.load_state_dict(state, strict=True)
    return ckpt
