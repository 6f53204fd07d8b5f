"""Microsoft 7-Scenes: ``frame-XXXXXX.color.(png|jpg)``, ``.depth.png`` (millimetres, 0 and 65535 invalid),
``.pose.txt`` (4x4 camera-to-world); one folder per sequence (``seq-01`` ...), K = 585/585/320/240 unless a
``camera-intrinsics.txt`` says otherwise. Colour and depth are not registered to each other (a few pixels off)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np

from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.readers import read_depth_png, read_matrix, read_rgb

__all__ = ["SevenScenesDataset", "SEVEN_SCENES_K"]

SEVEN_SCENES_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


def _frames(d: Path, K: np.ndarray) -> List[Frame]:
    frames = []
    for pose_path in sorted(d.glob("frame-*.pose.txt")):
        stem = pose_path.name[: -len(".pose.txt")]
        color = next((d / f"{stem}.color.{ext}" for ext in ("png", "jpg") if (d / f"{stem}.color.{ext}").is_file()),
                     None)
        if color is None:
            raise FileNotFoundError(f"7-Scenes frame {d / stem} has a pose but no colour image (.color.png/.jpg)")
        depth = d / f"{stem}.depth.png"
        frames.append(Frame(stem, functools.partial(read_rgb, str(color)), K, read_matrix(pose_path, (4, 4)),
                            functools.partial(read_depth_png, str(depth), 1000.0, (0, 65535))
                            if depth.is_file() else None))
    return frames


class SevenScenesDataset(PosedFramesDataset):
    """7-Scenes sequences.

    Args:
        path: a sequence folder (with ``frame-*.pose.txt``), or a scene folder with ``seq-*`` subfolders.
        num_views: views per sample, the source included.
        size: output ``(W, H)``.
        K: optional (3, 3) intrinsics (default: ``camera-intrinsics.txt`` if present, else 585/585/320/240).
        **kw: grouping and other options of :class:`PosedFramesDataset` (default ``grouping="gap"``, ``gap=1``).
    """

    def __init__(self, path: Union[str, Path], num_views: int = 2, size=(320, 256), K: Optional[np.ndarray] = None,
                 **kw):
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"7-Scenes folder not found: {root}")
        dirs = [root] if any(root.glob("frame-*.pose.txt")) else sorted(
            d for d in root.iterdir() if d.is_dir() and any(d.glob("frame-*.pose.txt")))
        if not dirs:
            raise FileNotFoundError(f"{root}: no 7-Scenes frames (frame-*.pose.txt) found")
        sequences: Dict[str, List[Frame]] = {}
        for d in dirs:
            k_file = next((p for p in (d / "camera-intrinsics.txt", root / "camera-intrinsics.txt") if p.is_file()),
                          None)
            Kd = np.asarray(K, np.float64) if K is not None else (read_matrix(k_file, (3, 3)) if k_file else
                                                                  SEVEN_SCENES_K)
            sequences[d.name] = _frames(d, Kd)
        super().__init__(sequences, num_views=num_views, size=size, **kw)
