"""The files of a reconstruction, each written atomically (a temporary file renamed into place), so that an
interrupted run leaves every file either in its previous complete state or in its new one.

Layout of ``OUT``: ``trajectory.txt`` (TUM, camera-to-world of the keyframes), ``trajectory_chained.txt`` (the
same before the bundle adjustment), ``colmap/`` (a COLMAP model: cameras, images, points), ``keyframes/<stem>/``
(what ``fmd infer`` writes for each keyframe), ``fused.ply``, ``summary.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = ["SUMMARY_KIND", "check_output_folder", "prepare_output_folder", "write_text_atomic", "write_json_atomic",
           "write_trajectory", "write_model_atomic"]

SUMMARY_KIND = "fmd reconstruct"


def check_output_folder(out: str | os.PathLike) -> Path:
    """Refuse an ``out`` that :func:`prepare_output_folder` would refuse, without touching it.

    Raises:
        ValueError: ``out`` is a file, or a non-empty folder that is not a reconstruction.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        summary = out / "summary.json"
        try:
            kind = json.loads(summary.read_text()).get("kind") if summary.is_file() else None
        except (OSError, ValueError):
            kind = None
        if kind != SUMMARY_KIND:
            raise ValueError(f"--out {str(out)!r} is a non-empty folder that is not an fmd reconstruct result; "
                             "give a new or empty folder")
    return out


def prepare_output_folder(out: str | os.PathLike) -> Path:
    """Create ``out``, or empty it when it holds an earlier reconstruction.

    Raises:
        ValueError: ``out`` is a file, or a non-empty folder that is not a reconstruction (nothing is deleted).
    """
    out = check_output_folder(out)
    if out.is_dir():
        for child in list(out.iterdir()):
            shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, (np.ndarray, torch.Tensor)):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_json_atomic(path: str | os.PathLike, data: dict) -> Path:
    """Write ``data`` as indented JSON (numpy values and paths converted) atomically."""
    return write_text_atomic(path, json.dumps(data, indent=2, default=_json_default, allow_nan=True) + "\n")


def write_trajectory(path: str | os.PathLike, timestamps: Sequence[float], cam2world: np.ndarray,
                     names: Sequence[str]) -> Path:
    """Write camera-to-world poses as TUM lines ``timestamp tx ty tz qx qy qz qw`` (atomically).

    Args:
        path: the file.
        timestamps: ``N`` timestamps (:func:`fmnet.reconstruct.frame_timestamp`).
        cam2world: ``(N, 4, 4)`` poses.
        names: the ``N`` frames' file names (listed in the header).

    Returns:
        ``path``; :func:`fmnet.io.read_tum` reads it back.
    """
    import fmgeo

    T = np.asarray(cam2world, dtype=np.float64).reshape(-1, 4, 4)
    if len(timestamps) != len(T) or len(names) != len(T):
        raise ValueError(f"write_trajectory: {len(timestamps)} timestamps, {len(names)} names, {len(T)} poses")
    lines = ["# timestamp tx ty tz qx qy qz qw  (camera-to-world, world = the first keyframe's camera unless "
             "aligned; fmd reconstruct)", "# frames: " + " ".join(names)]
    for ts, M in zip(timestamps, T):
        q = fmgeo.matrix_to_quaternion(torch.from_numpy(np.ascontiguousarray(M[:3, :3])))[[1, 2, 3, 0]].numpy()
        stamp = f"{ts:.6f}" if float(ts) != int(ts) else str(int(ts))
        lines.append(" ".join([stamp] + [f"{v:.9g}" for v in (*M[:3, 3], *q)]))
    return write_text_atomic(path, "\n".join(lines) + "\n")


def write_model_atomic(folder: str | os.PathLike, reconstruction) -> Path:
    """Write a ``pycolmap.Reconstruction`` (binary) into ``folder``, replacing an earlier model there at once."""
    folder = Path(folder)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        reconstruction.write_binary(str(tmp))
        os.chmod(tmp, 0o755)
        old = folder.with_name(f".{folder.name}.old")
        if folder.exists():
            if old.exists():
                shutil.rmtree(old)
            folder.rename(old)
        tmp.rename(folder)
        if old.exists():
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder
