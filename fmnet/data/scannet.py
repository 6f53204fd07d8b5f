"""ScanNet-style folders: ``color/`` (jpg/png), ``pose/`` (4x4 camera-to-world text), ``intrinsic/``
(``intrinsic_color.txt`` / ``intrinsic_depth.txt``, 4x4 or 3x3) and optionally ``depth/`` (16-bit PNG, mm).

ScanNet marks lost tracking with non-finite (``-inf``) poses; such frames are skipped (and logged). The
intrinsics file that matches the colour image size is used: ``intrinsic_color.txt`` for the raw 1296x968 colour,
``intrinsic_depth.txt`` for colour already resized to the 640x480 depth resolution (as in the exported test
splits). Depth (when present) must have the colour image's size, else it is resized (nearest/area) with it.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Dict, List, Union

import numpy as np

from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.readers import read_depth_png, read_matrix, read_rgb
from fmnet.data.transforms import resize_depth

__all__ = ["ScanNetDataset"]

logger = logging.getLogger(__name__)
_IMG_EXT = (".jpg", ".png", ".jpeg")


def _intrinsics(d: Path, width: int, height: int) -> np.ndarray:
    cands = [d / "intrinsic" / "intrinsic_color.txt", d / "intrinsic" / "intrinsic_depth.txt"]
    found = [p for p in cands if p.is_file()]
    if not found:
        raise FileNotFoundError(f"{d / 'intrinsic'}: neither intrinsic_color.txt nor intrinsic_depth.txt found")
    best = None
    for p in found:
        m = np.loadtxt(str(p), ndmin=2)
        if m.shape not in ((3, 3), (4, 4)):
            raise ValueError(f"{p}: intrinsics must be 3x3 or 4x4, got {m.shape}")
        K = m[:3, :3].astype(np.float64)
        # principal point near the image centre: the file belongs to this resolution
        score = abs(K[0, 2] - (width - 1) / 2) / width + abs(K[1, 2] - (height - 1) / 2) / height
        if best is None or score < best[0]:
            best = (score, K, p)
    if best[0] > 0.15:
        raise ValueError(f"{d}: no intrinsics file fits the {width}x{height} colour images "
                         f"(closest {best[2].name}: cx={best[1][0, 2]:.1f}, cy={best[1][1, 2]:.1f})")
    return best[1]


def _depth_resized(path: str, width: int, height: int) -> np.ndarray:
    d = read_depth_png(path, 1000.0, (0,))
    return resize_depth(d, (width, height)) if d.shape != (height, width) else d


class ScanNetDataset(PosedFramesDataset):
    """ScanNet-style scenes.

    Args:
        path: a scene folder (``color/``, ``pose/``, ``intrinsic/``) or a folder of such scene folders.
        num_views: views per sample, the source included.
        size: output ``(W, H)``.
        **kw: grouping and other options of :class:`PosedFramesDataset` (default ``grouping="gap"``, ``gap=1``;
            ScanNet frame ids of exported subsets are not consecutive, ``gap`` counts listed frames).
    """

    def __init__(self, path: Union[str, Path], num_views: int = 2, size=(320, 256), **kw):
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"ScanNet folder not found: {root}")
        dirs = [root] if (root / "color").is_dir() else sorted(d for d in root.iterdir() if (d / "color").is_dir())
        if not dirs:
            raise FileNotFoundError(f"{root}: no ScanNet scene (color/ folder) found")
        sequences: Dict[str, List[Frame]] = {}
        for d in dirs:
            images = sorted((p for p in (d / "color").iterdir() if p.suffix.lower() in _IMG_EXT),
                            key=lambda p: (len(p.stem), p.stem))
            if not images:
                raise FileNotFoundError(f"{d / 'color'}: no images")
            first = read_rgb(images[0])
            h, w = first.shape[:2]
            K = _intrinsics(d, w, h)
            frames, skipped = [], 0
            for img in images:
                pose_path = d / "pose" / f"{img.stem}.txt"
                if not pose_path.is_file():
                    raise FileNotFoundError(f"ScanNet pose file not found: {pose_path}")
                pose = read_matrix(pose_path, (4, 4))
                if not np.isfinite(pose).all():
                    skipped += 1
                    continue
                dep = d / "depth" / f"{img.stem}.png"
                frames.append(Frame(img.stem, functools.partial(read_rgb, str(img)), K, pose,
                                    functools.partial(_depth_resized, str(dep), w, h) if dep.is_file() else None))
            if skipped:
                logger.info("%s: skipped %d frame(s) with non-finite (lost tracking) poses", d, skipped)
            sequences[d.name] = frames
        super().__init__(sequences, num_views=num_views, size=size, **kw)
