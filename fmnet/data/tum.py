"""TUM RGB-D: the standard sequence layout and the two-view pair layout of the shared sample.

Standard layout (one folder per sequence, e.g. ``rgbd_dataset_freiburg1_xyz``): ``rgb.txt`` and ``depth.txt``
(``timestamp path`` lines), ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world of the
colour camera, quaternion in x y z w order). RGB frames are associated with the nearest depth and pose
timestamps (within ``max_dt`` seconds); depth PNGs hold metres x 5000, 0 = missing.

Pair layout (``case_N/img_prev.png, img_curr.png, dep_prev.png, pose_prev.txt, pose_curr.txt`` with one pose
line ``tx ty tz qx qy qz qw``): ``prev`` is the source, ``curr`` the target. Only ``dep_prev`` is used (in the
shared sample ``case_2/dep_curr.png`` is a copy of ``case_1/dep_curr.png``), so these samples have source depth
but no GT flow.
"""

from __future__ import annotations

import bisect
import functools
import logging
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

import fmgeo
from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.readers import read_depth_png, read_matrix, read_rgb

__all__ = ["TUMDataset", "TUM_K", "pose_from_tum", "read_tum_list", "associate"]

logger = logging.getLogger(__name__)

TUM_K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])  # ROS default Kinect
TUM_DEPTH_SCALE = 5000.0


def pose_from_tum(values: Sequence[float]) -> np.ndarray:
    """4x4 camera-to-world pose from ``tx ty tz qx qy qz qw`` (TUM order: quaternion x y z w)."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (7,) or not np.isfinite(v).all():
        raise ValueError(f"a TUM pose needs 7 finite values 'tx ty tz qx qy qz qw', got {list(values)}")
    q = torch.tensor(v[[6, 3, 4, 5]])  # -> w x y z for fmgeo
    T = np.eye(4)
    T[:3, :3] = fmgeo.quaternion_to_matrix(q[None])[0].numpy()
    T[:3, 3] = v[:3]
    return T


def read_tum_list(path: Union[str, Path]) -> List[Tuple[float, List[str]]]:
    """Read a TUM list file (``#`` comments): ``[(timestamp, [fields...]), ...]``."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"TUM list file not found: {p}")
    out = []
    for n, line in enumerate(p.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1:]))
        except ValueError:
            raise ValueError(f"{p}:{n}: expected 'timestamp ...', got {line!r}") from None
    return out


def associate(stamps: Sequence[float], ref: Sequence[float], max_dt: float) -> List[Optional[int]]:
    """Index of the nearest ``ref`` timestamp for each of ``stamps`` (None if farther than ``max_dt``)."""
    order = np.argsort(ref)
    sref = [ref[i] for i in order]
    out: List[Optional[int]] = []
    for s in stamps:
        j = bisect.bisect_left(sref, s)
        cands = [c for c in (j - 1, j) if 0 <= c < len(sref)]
        best = min(cands, key=lambda c: abs(sref[c] - s)) if cands else None
        out.append(int(order[best]) if best is not None and abs(sref[best] - s) <= max_dt else None)
    return out


def _read_k(folder: Path) -> Optional[np.ndarray]:
    for name in ("kinect_params.txt", "intrinsics.txt", "K.txt"):
        p = folder / name
        if p.is_file():
            return read_matrix(p, (3, 3))
    return None


def _pose_file(path: str) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"TUM pose file not found: {p}")
    vals = p.read_text().split()
    try:
        return pose_from_tum([float(x) for x in vals])
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


class TUMDataset(PosedFramesDataset):
    """TUM RGB-D sequences (standard layout) or two-view pairs (``case_*`` layout).

    Args:
        path: a sequence folder, a folder of sequence folders, or a folder of ``case_*`` pair folders.
        num_views: views per sample, the source included (pairs allow only 2).
        size: output ``(W, H)``.
        K: (3, 3) intrinsics; default from ``kinect_params.txt`` if present, else the ROS default 525/525/319.5/
            239.5 (the official fr1 calibration is 517.3/516.5/318.6/255.3 with distortion; images are not
            undistorted).
        max_dt: timestamp association tolerance in seconds.
        **kw: grouping and other options of :class:`PosedFramesDataset` (default ``grouping="gap"``, ``gap=1``).
    """

    def __init__(self, path: Union[str, Path], num_views: int = 2, size=(320, 256), K: Optional[np.ndarray] = None,
                 max_dt: float = 0.02, **kw):
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"TUM folder not found: {root}")
        K_file = _read_k(root)
        K_default = np.asarray(K, np.float64) if K is not None else (K_file if K_file is not None else TUM_K)
        sequences: Dict[str, List[Frame]] = {}
        seq_dirs = [root] if (root / "rgb.txt").is_file() else sorted(d for d in root.iterdir()
                                                                        if (d / "rgb.txt").is_file())
        pair_dirs = sorted(d for d in root.iterdir() if d.is_dir() and (d / "img_prev.png").is_file())
        if (root / "img_prev.png").is_file():
            pair_dirs = [root]
        for d in seq_dirs:
            sequences[d.name] = self._sequence(d, K_default, max_dt)
        for d in pair_dirs:
            for name in ("img_prev.png", "img_curr.png", "dep_prev.png", "pose_prev.txt", "pose_curr.txt"):
                if not (d / name).is_file():
                    raise FileNotFoundError(f"TUM pair folder {d} lacks {name}")
            sequences[d.name] = [
                Frame("prev", functools.partial(read_rgb, str(d / "img_prev.png")), K_default,
                      _pose_file(str(d / "pose_prev.txt")),
                      functools.partial(read_depth_png, str(d / "dep_prev.png"), TUM_DEPTH_SCALE, (0,))),
                Frame("curr", functools.partial(read_rgb, str(d / "img_curr.png")), K_default,
                      _pose_file(str(d / "pose_curr.txt"))),
            ]
        if not sequences:
            raise FileNotFoundError(f"{root}: neither a TUM sequence (rgb.txt) nor pair folders (img_prev.png)")
        if pair_dirs and not seq_dirs:
            kw.setdefault("grouping", "all")
        super().__init__(sequences, num_views=num_views, size=size, **kw)

    @staticmethod
    def _sequence(d: Path, K: np.ndarray, max_dt: float) -> List[Frame]:
        rgb = read_tum_list(d / "rgb.txt")
        depth = read_tum_list(d / "depth.txt") if (d / "depth.txt").is_file() else []
        gt = read_tum_list(d / "groundtruth.txt") if (d / "groundtruth.txt").is_file() else []
        di = associate([s for s, _ in rgb], [s for s, _ in depth], max_dt) if depth else [None] * len(rgb)
        gi = associate([s for s, _ in rgb], [s for s, _ in gt], max_dt) if gt else [None] * len(rgb)
        frames = []
        skipped = 0
        for (stamp, fields), j, g in zip(rgb, di, gi):
            if gt and g is None:
                skipped += 1  # no pose within max_dt: not usable for posed samples
                continue
            pose = None
            if g is not None:
                try:
                    pose = pose_from_tum([float(x) for x in gt[g][1]])
                except ValueError as exc:
                    raise ValueError(f"{d / 'groundtruth.txt'} at t={gt[g][0]}: {exc}") from None
            dep = (functools.partial(read_depth_png, str(d / depth[j][1][0]), TUM_DEPTH_SCALE, (0,))
                   if j is not None else None)
            frames.append(Frame(f"{stamp:.6f}", functools.partial(read_rgb, str(d / fields[0])), K, pose, dep))
        if skipped:
            logger.info("%s: %d of %d RGB frames have no pose within %.3f s and are skipped", d, skipped, len(rgb),
                        max_dt)
        return frames
