"""Exporting a training run as shippable weights.

(Loading any checkpoint kind as an FMD is :func:`fmnet.model.load_any_model`, re-exported here.)

``export_run(OUT, DEST)`` writes:

- ``DEST`` (e.g. ``fmnet/weights/fmd_default.pt``): an ``FMD.save`` file in float16 of the run's best checkpoint
  of its last stage (``OUT/checkpoints/best.pt``), or of the final model when no validation ran;
- ``DEST`` with ``.json``: the record (training config, model config, sha256 and size of the ``.pt``, the training
  command, the export command, steps, best and final validation metrics, UTC time);
- ``<stem>_train.csv`` and ``<stem>_val.csv`` next to it: copies of the training curve and validation rows.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

from fmnet.checkpoint import read_checkpoint
from fmnet.config import FMDConfig
from fmnet.model import FMD, load_any_model  # noqa: F401  (load_any_model: re-exported, it lives with the model)
from fmnet.train.checkpoint import latest_checkpoint, load_checkpoint

__all__ = ["sha256_of", "load_any_model", "export_run", "average_weights"]


def sha256_of(path: str | Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def export_run(run_dir: str | Path, dest: str | Path, command: str | None = None, checkpoint: str = "best") -> Path:
    """Exports a run's final weights to ``dest`` (fp16) with its ``.json`` record and training-curve CSVs.

    Args:
        run_dir: the training run folder (``--out`` of ``fmd train``).
        dest: the ``.pt`` to write.
        command: the export command line for the record (default: this process's ``sys.argv``).
        checkpoint: ``"best"`` (default): the best validation of the last stage (``best.pt``; the last weights
            when no validation ran); ``"last"``: the last weights (``last.pt``), e.g. when the validation pairs
            are the ones the export will be scored on, so that no checkpoint is chosen on them.

    Returns:
        ``dest``.

    Raises:
        FileNotFoundError: the run has no checkpoint.
        ValueError: ``checkpoint`` is neither ``"best"`` nor ``"last"``.
    """
    if checkpoint not in ("best", "last"):
        raise ValueError(f"checkpoint must be 'best' or 'last', got {checkpoint!r}")
    run = Path(run_dir)
    last = latest_checkpoint(run)
    if last is None:
        raise FileNotFoundError(f"export: {run} has no checkpoints/last.pt (is it a `fmd train --out` folder?)")
    ckpt = load_checkpoint(last)
    best_path = run / "checkpoints" / "best.pt"
    best = ckpt.get("best") or {}
    last_stage = len(ckpt["config"]["stages"]) - 1
    use_best = checkpoint == "best" and best_path.is_file() and best.get("stage_index") == ckpt["stage_index"]
    model = FMD(FMDConfig.from_dict(ckpt["model_config"]))
    if use_best:
        b = read_checkpoint(best_path)
        model.load_state_dict(b["state_dict"], strict=True)
    else:
        model.load_state_dict(ckpt["model"], strict=True)
    dest = Path(dest)
    train_command = ckpt.get("command") or ""
    extra = {"source": "best" if use_best else "last", "step": int(best["step"]) if use_best else int(ckpt["step"]),
             "train_command": train_command}
    model.save(dest, extra=extra, half=True)
    os.chmod(dest, 0o644)  # shipped file: readable by everyone (the atomic write creates it private)
    stem = dest.with_suffix("")
    copies = {}
    for name in ("train", "val"):
        src = run / f"{name}.csv"
        if src.is_file():
            target = stem.parent / f"{stem.name}_{name}.csv"
            shutil.copyfile(src, target)
            copies[f"{name}_csv"] = target.name
    record: dict[str, Any] = {
        "weights": dest.name,
        "sha256": sha256_of(dest),
        "size_bytes": dest.stat().st_size,
        "dtype": "float16",
        "source_checkpoint": "best" if use_best else "last",
        "exported_step": extra["step"],
        "steps_done": int(ckpt["step"]),
        "steps_total": int(sum(s["steps"] for s in ckpt["config"]["stages"])),
        "finished": bool(ckpt.get("done")) and ckpt["stage_index"] == last_stage,
        "command": train_command,
        "commands": list(ckpt.get("commands") or [train_command]),
        "export_command": command if command is not None else " ".join(["fmd", *sys.argv[1:]]),
        "best": best,
        "final_metrics": ckpt.get("last_val") or {},
        "config": ckpt["config"],
        "model_config": ckpt["model_config"],
        "parameters": sum(p.numel() for p in model.parameters()),
        "exported_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        **copies,
    }
    dest.with_suffix(".json").write_text(json.dumps(record, indent=2, sort_keys=False) + "\n")
    return dest


def average_weights(paths: list[str | Path], dest: str | Path, command: str | None = None) -> Path:
    """The uniform average of several weights of one network (checkpoint averaging), written as shippable weights.

    Averaging the weights of the last checkpoints of a run (e.g. those ``log.keep_every`` keeps) smooths the
    step-to-step noise of its last steps, as in Izmailov et al. 2018 (SWA) and fairseq's checkpoint averaging;
    whether it helps a given run is measured, not assumed (docs/training.md). Floating tensors are averaged in
    float64; integer buffers are taken from the last file.

    Args:
        paths: ``FMD.save`` files, training checkpoints or run folders (:func:`load_any_model`), of one
            configuration; at least one.
        dest: the ``.pt`` to write (float16), with a ``.json`` record beside it (the sources, their sha256, the
            command).
        command: the command line for the record (default: this process's ``sys.argv``).

    Returns:
        ``dest``.

    Raises:
        ValueError: no paths, or files of different configurations or parameter names.
        FileNotFoundError: a path holds no weights.
    """
    if not paths:
        raise ValueError("average_weights: give at least one weights file")
    models = [load_any_model(p) for p in paths]
    config = models[0].config.to_dict()
    keys = list(models[0].state_dict())
    for p, m in zip(paths[1:], models[1:]):
        if m.config.to_dict() != config:
            raise ValueError(f"average_weights: {p} holds another network configuration than {paths[0]}")
        if list(m.state_dict()) != keys:
            raise ValueError(f"average_weights: {p} has other parameter names than {paths[0]}")
    states = [m.state_dict() for m in models]
    avg = {}
    for k in keys:
        ref = states[-1][k]
        if ref.is_floating_point():
            avg[k] = (sum(s[k].double() for s in states) / len(states)).to(ref.dtype)
        else:
            avg[k] = ref.clone()
    model = FMD(FMDConfig.from_dict(config))
    model.load_state_dict(avg, strict=True)
    dest = Path(dest)
    sources = [{"path": str(p), "sha256": sha256_of(p) if Path(p).is_file() else None} for p in paths]
    model.save(dest, extra={"source": "average", "averaged": [str(p) for p in paths]}, half=True)
    os.chmod(dest, 0o644)
    record = {
        "weights": dest.name, "sha256": sha256_of(dest), "size_bytes": dest.stat().st_size, "dtype": "float16",
        "source_checkpoint": "average", "averaged": sources,
        "command": command if command is not None else " ".join(sys.argv),
        "model_config": config, "parameters": sum(p.numel() for p in model.parameters()),
        "exported_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    dest.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    return dest
