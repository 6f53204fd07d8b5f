"""KITTI odometry: rectified frames of one camera, its projection matrix, and the ground-truth poses.

Two layouts are read:

- the benchmark's: ``sequences/XX/image_0/*.png`` (or ``image_1`` / ``image_2`` / ``image_3``),
  ``sequences/XX/calib.txt`` (lines ``P0: ...`` .. ``P3: ...``, each a row-major 3x4 projection matrix) and the
  poses in ``poses/XX.txt`` (the folder ``poses`` beside ``sequences``) or a ``poses.txt`` in the sequence folder;
- a single folder with ``image_l`` (or ``image_0`` ...), ``calib.txt`` (unlabelled rows are P0, P1, ...) and
  ``poses.txt``.

Poses are one line of 12 numbers per frame, the row-major 3x4 ``[R | t]`` of camera 0 in the frame of the first
frame (camera-to-world, OpenCV axes). The intrinsics are ``P[:, :3]`` of the camera read; KITTI's rectified
cameras share camera 0's orientation, so for cameras 1-3 the poses are those of camera 0 shifted by the baseline
``P[:, 3] / fx`` along x (exact for the rectified rig). No depth ground truth: samples have ``has_depth = False``
and serve pose (and depth-with-known-pose) evaluation.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np

from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.readers import read_rgb

__all__ = ["KITTIOdometryDataset", "read_kitti_calib", "read_kitti_poses"]

_IMAGE_DIRS = {"image_0": 0, "image_l": 0, "image_1": 1, "image_r": 1, "image_2": 2, "image_3": 3}


def read_kitti_calib(path: Union[str, Path]) -> Dict[int, np.ndarray]:
    """Projection matrices of a KITTI ``calib.txt``.

    Args:
        path: the file; lines ``P0: v1 .. v12`` (other labels such as ``Tr:`` are skipped) or unlabelled rows of
            12 numbers (taken as P0, P1, ... in order).

    Returns:
        Mapping camera index -> (3, 4) float64 projection matrix.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"KITTI calibration file not found: {p}")
    out: Dict[int, np.ndarray] = {}
    for n, line in enumerate(p.read_text().splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        label, _, rest = line.partition(":") if ":" in line else ("", "", line)
        if label and not (label.startswith("P") and label[1:].isdigit()):
            continue
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise ValueError(f"{p}:{n}: cannot parse a projection matrix from {line[:60]!r}") from None
        if values.size != 12 or not np.isfinite(values).all():
            raise ValueError(f"{p}:{n}: a projection matrix needs 12 finite numbers, got {values.size}")
        out[int(label[1:]) if label else len(out)] = values.reshape(3, 4)
    if not out:
        raise ValueError(f"{p}: no projection matrix (P0 ...) found")
    return out


def read_kitti_poses(path: Union[str, Path]) -> np.ndarray:
    """KITTI odometry poses: ``(F, 4, 4)`` float64 camera-to-world matrices from lines of 12 numbers."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"KITTI poses file not found: {p}")
    try:
        m = np.loadtxt(str(p), dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{p}: cannot parse KITTI poses ({exc})") from None
    if m.shape[1] != 12 or not np.isfinite(m).all():
        raise ValueError(f"{p}: KITTI poses need 12 finite numbers per line, got {m.shape[1]} per line")
    T = np.tile(np.eye(4), (len(m), 1, 1))
    T[:, :3, :] = m.reshape(-1, 3, 4)
    return T


def _poses_file(seq: Path) -> Optional[Path]:
    for cand in (seq / "poses.txt", seq.parent.parent / "poses" / f"{seq.name}.txt"):
        if cand.is_file():
            return cand
    return None


def _sequence(seq: Path, camera: Optional[int]) -> List[Frame]:
    dirs = {name: idx for name, idx in _IMAGE_DIRS.items() if (seq / name).is_dir()}
    if camera is not None:
        dirs = {name: idx for name, idx in dirs.items() if idx == camera}
    if not dirs:
        want = "image_0 / image_l ... image_3" if camera is None else f"the folder of camera {camera}"
        raise FileNotFoundError(f"{seq}: no KITTI image folder ({want}) found")
    image_dir, cam = min(dirs.items(), key=lambda kv: kv[1])
    P = read_kitti_calib(seq / "calib.txt")
    if cam not in P:
        raise ValueError(f"{seq / 'calib.txt'}: no projection matrix P{cam} for {image_dir}")
    K = P[cam][:, :3].copy()
    if abs(K[0, 0]) < 1e-9 or not np.isfinite(np.linalg.cond(K)) or np.linalg.cond(K) > 1e12:
        raise ValueError(f"{seq / 'calib.txt'}: P{cam} has a non-invertible intrinsic part {K.tolist()}")
    pose_file = _poses_file(seq)
    if pose_file is None:
        raise FileNotFoundError(f"{seq}: no poses (poses.txt in the folder or poses/{seq.name}.txt beside "
                                f"sequences/)")
    poses = read_kitti_poses(pose_file)
    images = sorted(p for p in (seq / image_dir).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if len(images) != len(poses):
        raise ValueError(f"{seq}: {len(images)} images in {image_dir} but {len(poses)} poses in {pose_file}")
    # camera `cam` sits at x = -P[0, 3] / fx in camera 0's frame (rectified rig, same orientation)
    offset = np.eye(4)
    offset[0, 3] = -P[cam][0, 3] / K[0, 0]
    return [Frame(f"{seq.name}/{img.stem}", functools.partial(read_rgb, str(img)), K, T @ offset)
            for img, T in zip(images, poses)]


class KITTIOdometryDataset(PosedFramesDataset):
    """KITTI odometry sequences (pose ground truth, no depth).

    Args:
        path: a sequence folder (with ``calib.txt`` and an image folder), or a folder of sequences
            (e.g. ``dataset/sequences``; poses read from ``dataset/poses/XX.txt`` or each ``poses.txt``).
        num_views: views per sample, the source included.
        size: output ``(W, H)``.
        camera: which camera's folder to read (0-3); default the lowest one present.
        **kw: grouping and other options of :class:`PosedFramesDataset` (default ``grouping="gap"``, ``gap=1``).
    """

    def __init__(self, path: Union[str, Path], num_views: int = 2, size=(320, 256), camera: Optional[int] = None,
                 **kw):
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"KITTI odometry folder not found: {root}")
        if camera is not None and camera not in (0, 1, 2, 3):
            raise ValueError(f"camera must be 0, 1, 2 or 3, got {camera!r}")
        seqs = [root] if (root / "calib.txt").is_file() else sorted(
            d for d in root.iterdir() if d.is_dir() and (d / "calib.txt").is_file())
        if not seqs:
            raise FileNotFoundError(f"{root}: no KITTI odometry sequence (a folder with calib.txt) found")
        kw.setdefault("with_flow", False)
        super().__init__({s.name: _sequence(s, camera) for s in seqs}, num_views=num_views, size=size, **kw)
