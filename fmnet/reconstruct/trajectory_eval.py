"""Scoring a trajectory: ATE RMSE after a Sim(3) (Umeyama) alignment and the relative pose error (RPE).

Trajectories are camera-to-world ``(N, 4, 4)`` float64 poses with one timestamp per pose (the TUM format's first
column). ``fmd reconstruct`` writes the frame's own timestamp when its file name is a number (TUM, KITTI), else the
last integer in its name (7-Scenes ``frame-000120.color.jpg`` -> 120), else its index in the folder
(:func:`frame_timestamp`); :func:`read_ground_truth` gives the ground truth of a shared sequence the same way.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["frame_timestamp", "umeyama_alignment", "associate_timestamps", "TrajectoryErrors",
           "trajectory_errors", "read_trajectory", "read_ground_truth", "evaluate_trajectory"]


def frame_timestamp(name: str, index: int) -> float:
    """The timestamp of a frame in ``trajectory.txt``: its stem as a number, else its last integer, else ``index``.

    Args:
        name: the image's file name (``1305031242.693671.png``, ``000012.png``, ``frame-000120.color.jpg``).
        index: its position in the input sequence (used when the name holds no number).

    Returns:
        The timestamp as a float.
    """
    stem = Path(name).name
    for ext in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".webp"):
        if stem.lower().endswith(ext):
            stem = stem[: -len(ext)]
            break
    try:
        return float(stem)
    except ValueError:
        pass
    digits = re.findall(r"\d+", stem)
    return float(digits[-1]) if digits else float(index)


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = True
                      ) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``dst ~ s R src + t`` minimising the squared distances (Umeyama 1991).

    Args:
        src: ``(N, 3)`` points (the estimated camera centres).
        dst: ``(N, 3)`` the same points in the target frame (ground truth); at least 3 non-collinear points fix
            the rotation (2 leave a roll about their line free: the SVD then picks one).
        with_scale: estimate the scale (Sim(3)); False gives SE(3) with ``s = 1``.

    Returns:
        ``(s, R (3, 3), t (3,))``.

    Raises:
        ValueError: shapes that differ, fewer than 2 points, non-finite values, or all ``src`` points equal.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"umeyama_alignment: expected two (N, 3) arrays, got {src.shape} and {dst.shape}")
    if src.shape[0] < 2:
        raise ValueError(f"umeyama_alignment: at least 2 poses are needed, got {src.shape[0]}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("umeyama_alignment: non-finite positions")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs ** 2).sum(1).mean())
    if var_s < 1e-18:
        raise ValueError("umeyama_alignment: all estimated positions coincide (no motion to align)")
    cov = xd.T @ xs / src.shape[0]
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def associate_timestamps(est: np.ndarray, gt: np.ndarray, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(i, j)`` of an estimated and a ground-truth timestamp within ``max_dt`` (nearest, one-to-one).

    Returns:
        ``(est_index (M,), gt_index (M,))`` int arrays, in the order of ``est``.
    """
    est = np.asarray(est, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if gt.size == 0 or est.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(gt)
    g = gt[order]
    pos = np.clip(np.searchsorted(g, est), 1, len(g) - 1) if len(g) > 1 else np.zeros(len(est), int)
    cand = np.stack([pos - 1, pos], 1) if len(g) > 1 else pos[:, None]
    best = cand[np.arange(len(est)), np.abs(g[cand] - est[:, None]).argmin(1)]
    ok = np.abs(g[best] - est) <= max_dt
    ei, gi = np.flatnonzero(ok), order[best[ok]]
    _, first = np.unique(gi, return_index=True)  # one-to-one: the first estimate keeps a shared GT pose
    keep = np.sort(first)
    return ei[keep], gi[keep]


@dataclass
class TrajectoryErrors:
    """Errors of an estimated trajectory against the ground truth (after the alignment).

    Attributes:
        ate_rmse: RMSE of the camera centres after the alignment, in the ground truth's units (metres).
        ate_median, ate_max: median and largest centre error.
        rpe_trans_rmse: RMSE of the relative translation error between poses ``delta`` apart (est scaled by the
            alignment's ``scale``), ground-truth units.
        rpe_rot_deg: mean relative rotation error between poses ``delta`` apart, degrees.
        scale: the alignment's scale (ground-truth units per estimated unit).
        num_poses: poses compared (associated in both).
        num_estimated: poses in the estimate; ``num_ground_truth``: poses in the ground truth.
        gt_path_length: length of the compared ground-truth path.
        align: ``"sim3"``, ``"se3"`` or ``"none"``; ``delta``: the RPE's step (in compared poses).
    """

    ate_rmse: float
    ate_median: float
    ate_max: float
    rpe_trans_rmse: float
    rpe_rot_deg: float
    scale: float
    num_poses: int
    num_estimated: int
    num_ground_truth: int
    gt_path_length: float
    align: str
    delta: int

    def to_dict(self) -> dict:
        return asdict(self)


def _rot_angle_deg(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _check_poses(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{what}: expected (N, 4, 4) camera-to-world poses, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{what}: non-finite poses")
    return T


def trajectory_errors(est_c2w: np.ndarray, gt_c2w: np.ndarray, align: str = "sim3", delta: int = 1
                      ) -> TrajectoryErrors:
    """ATE and RPE of associated poses (``est_c2w[i]`` and ``gt_c2w[i]`` are the same frame).

    Args:
        est_c2w: ``(N, 4, 4)`` estimated camera-to-world poses.
        gt_c2w: ``(N, 4, 4)`` ground-truth camera-to-world poses.
        align: ``"sim3"`` (scale, rotation, translation: for monocular estimates), ``"se3"`` or ``"none"``.
        delta: the RPE compares pose ``i`` with ``i + delta``.

    Returns:
        :class:`TrajectoryErrors`.

    Raises:
        ValueError: shapes that differ, fewer than 3 poses for an alignment, an unknown ``align`` or ``delta < 1``.
    """
    est = _check_poses(est_c2w, "estimated trajectory")
    gt = _check_poses(gt_c2w, "ground-truth trajectory")
    if est.shape != gt.shape:
        raise ValueError(f"trajectory_errors: {est.shape[0]} estimated poses but {gt.shape[0]} ground-truth poses")
    if align not in ("sim3", "se3", "none"):
        raise ValueError(f"align must be 'sim3', 'se3' or 'none', got {align!r}")
    if delta < 1:
        raise ValueError(f"delta must be at least 1, got {delta}")
    n = est.shape[0]
    if n < (3 if align != "none" else 1):
        raise ValueError(f"trajectory_errors: {n} associated pose(s); an alignment needs at least 3")
    if align == "none":
        s, R, t = 1.0, np.eye(3), np.zeros(3)
    else:
        s, R, t = umeyama_alignment(est[:, :3, 3], gt[:, :3, 3], with_scale=align == "sim3")
    aligned = est[:, :3, 3] @ (s * R).T + t
    err = np.linalg.norm(aligned - gt[:, :3, 3], axis=1)
    d = min(delta, n - 1) if n > 1 else 0
    if d:
        def rel(T):
            return np.linalg.inv(T[:-d]) @ T[d:]

        Re, Rg = rel(est), rel(gt)
        te = Re[:, :3, 3] * s
        E = np.linalg.inv(Rg) @ np.concatenate([np.concatenate([Re[:, :3, :3], te[:, :, None]], 2),
                                                np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(Re), 1, 1))], 1)
        rpe_t = float(np.sqrt((np.linalg.norm(E[:, :3, 3], axis=1) ** 2).mean()))
        rpe_r = float(_rot_angle_deg(E[:, :3, :3]).mean())
    else:
        rpe_t = rpe_r = float("nan")
    length = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    return TrajectoryErrors(ate_rmse=float(np.sqrt((err ** 2).mean())), ate_median=float(np.median(err)),
                            ate_max=float(err.max()), rpe_trans_rmse=rpe_t, rpe_rot_deg=rpe_r, scale=float(s),
                            num_poses=n, num_estimated=n, num_ground_truth=n, gt_path_length=length, align=align,
                            delta=d)


def read_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory file: ``(timestamps (N,), cam2world (N, 4, 4))`` (see :func:`fmnet.io.read_tum`)."""
    from fmnet.io import read_tum

    return read_tum(path)


def _read_kitti_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from fmnet.data.kitti import read_kitti_poses

    T = read_kitti_poses(path)
    return np.arange(len(T), dtype=np.float64), T


def read_ground_truth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth camera-to-world poses with the timestamps ``fmd reconstruct`` writes for the same frames.

    Args:
        path: a TUM trajectory file (``timestamp tx ty tz qx qy qz qw``), a KITTI poses file (12 numbers a line,
            timestamps = line index), or a folder of a shared sequence read by its loader: a 7-Scenes sequence
            (``frame-*.pose.txt``; timestamps = frame numbers), a TUM RGB-D sequence (``rgb.txt`` +
            ``groundtruth.txt``; the ground truth at each rgb timestamp), a KITTI odometry sequence
            (``calib.txt`` + ``poses.txt``; timestamps = image numbers).

    Returns:
        ``(timestamps (M,), cam2world (M, 4, 4))``.

    Raises:
        FileNotFoundError: nothing at ``path``, or a folder of no known layout.
        ValueError: a file that is neither TUM nor KITTI poses.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"ground truth {str(path)!r} does not exist")
    if path.is_file():
        rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        if rows and all(len(r) == 12 for r in rows):
            return _read_kitti_file(path)
        if rows and all(len(r) == 8 for r in rows):
            return read_trajectory(path)
        raise ValueError(f"{str(path)!r}: neither a TUM trajectory (8 numbers a line) nor KITTI poses (12)")
    frames = None
    if any(path.glob("frame-*.pose.txt")):
        from fmnet.data.sevenscenes import SevenScenesDataset

        frames = next(iter(SevenScenesDataset(path, num_views=2).sequences.values()))
    elif (path / "rgb.txt").is_file():
        from fmnet.data.tum import TUMDataset

        frames = next(iter(TUMDataset(path, num_views=2).sequences.values()))
    elif (path / "calib.txt").is_file():
        from fmnet.data.kitti import KITTIOdometryDataset

        frames = next(iter(KITTIOdometryDataset(path, num_views=2).sequences.values()))
    if frames is None:
        raise FileNotFoundError(f"{str(path)!r}: no ground truth found (a TUM or KITTI poses file, or a 7-Scenes, "
                                "TUM RGB-D or KITTI odometry folder)")
    stamps = np.array([frame_timestamp(f.name, i) for i, f in enumerate(frames)], dtype=np.float64)
    return stamps, np.stack([np.asarray(f.cam2world, dtype=np.float64) for f in frames])


def evaluate_trajectory(est: str | Path | tuple, gt: str | Path | tuple, max_dt: float = 0.02,
                        align: str = "sim3", delta: int = 1) -> TrajectoryErrors:
    """``fmd eval-trajectory``: associate an estimate with the ground truth by timestamp and score it.

    Args:
        est: a TUM trajectory file, or ``(timestamps, cam2world)``.
        gt: anything :func:`read_ground_truth` reads, or ``(timestamps, cam2world)``.
        max_dt: largest timestamp difference of an association (frame numbers match exactly).
        align: see :func:`trajectory_errors`.
        delta: the RPE step, in associated poses.

    Returns:
        :class:`TrajectoryErrors` (``num_estimated``, ``num_ground_truth``: the poses before association).

    Raises:
        ValueError: fewer than 3 associated poses (naming the counts and ``max_dt``).
    """
    ts_e, T_e = est if isinstance(est, tuple) else read_trajectory(est)
    ts_g, T_g = gt if isinstance(gt, tuple) else read_ground_truth(gt)
    ei, gi = associate_timestamps(ts_e, ts_g, max_dt)
    need = 3 if align != "none" else 1
    if len(ei) < need:
        raise ValueError(f"only {len(ei)} of {len(ts_e)} estimated poses have a ground-truth pose within "
                         f"max_dt={max_dt:g} (of {len(ts_g)}); {need} are needed: do the timestamps refer to the "
                         "same frames?")
    res = trajectory_errors(np.asarray(T_e)[ei], np.asarray(T_g)[gi], align=align, delta=delta)
    res.num_estimated, res.num_ground_truth = int(len(ts_e)), int(len(ts_g))
    if not math.isfinite(res.ate_rmse):
        raise ValueError("the trajectory errors are not finite")
    return res
