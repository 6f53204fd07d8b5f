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

__all__ = ["sha256_of", "load_any_model", "export_run"]


def sha256_of(path: str | Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def export_run(run_dir: str | Path, dest: str | Path, command: str | None = None) -> Path:
    """Exports a run's final weights to ``dest`` (fp16) with its ``.json`` record and training-curve CSVs.

    Args:
        run_dir: the training run folder (``--out`` of ``fmd train``).
        dest: the ``.pt`` to write.
        command: the export command line for the record (default: this process's ``sys.argv``).

    Returns:
        ``dest``.

    Raises:
        FileNotFoundError: the run has no checkpoint.
    """
    run = Path(run_dir)
    last = latest_checkpoint(run)
    if last is None:
        raise FileNotFoundError(f"export: {run} has no checkpoints/last.pt (is it a `fmd train --out` folder?)")
    ckpt = load_checkpoint(last)
    best_path = run / "checkpoints" / "best.pt"
    best = ckpt.get("best") or {}
    last_stage = len(ckpt["config"]["stages"]) - 1
    use_best = best_path.is_file() and best.get("stage_index") == ckpt["stage_index"]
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
