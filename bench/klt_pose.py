"""The network's flow refined by pyramidal Lucas-Kanade at the images' own resolution, then one robust pose solve.

An evaluation method for ``fmd eval --method klt_pose:KLTMethod`` (with ``PYTHONPATH=bench``): ``FMD.predict`` of the
weights in ``$FMD_WEIGHTS`` (default: the shipped file) gives its flow; Shi-Tomasi corners of the source are tracked
into the target by OpenCV's pyramidal LK started at corner + network flow (``OPTFLOW_USE_INITIAL_FLOW``), kept where
the backward track returns within ``$KLT_FB`` px (default 0.5) and the track stays within ``$KLT_MAXDEV`` px
(default 8) of the network's flow; the pose is ``fmnet.pipeline.auto.joint_pose`` on them (MAGSAC++, recoverPose,
pycolmap's refinement). Too few tracks or a failed solve: the network's own pose (logged in ``info``).

Usage::

    PYTHONPATH=bench fmd eval --format teacher --data ../shared/data/real --option split=\\"val\\" \\
        --option 'only=["7scenes"]' --option cache_dir=\\"runs/teacher_cache\\" --size 640x480 --views 2 \\
        --method klt_pose:KLTMethod --samples out/klt/7scenes.jsonl
"""

from __future__ import annotations

import os

import numpy as np
import torch

import fmnet
from fmnet.evaluate import FMDMethod


def _grey(img: torch.Tensor) -> np.ndarray:
    a = (img.clamp(0, 1) * 255).round().byte().permute(1, 2, 0).cpu().numpy()
    return np.ascontiguousarray(a @ np.array([0.299, 0.587, 0.114]) if a.shape[2] == 3 else a[..., 0]).astype(np.uint8)


def klt_tracks(src: np.ndarray, tgt: np.ndarray, flow: np.ndarray, max_corners: int = 2000, fb_px: float = 0.5,
               max_dev_px: float = 8.0, win: int = 21, levels: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Corners of ``src`` ``(M, 2)`` and their LK tracks in ``tgt`` ``(M, 2)``, started at the flow ``(2, H, W)``."""
    import cv2

    p0 = cv2.goodFeaturesToTrack(src, maxCorners=max_corners, qualityLevel=0.005, minDistance=5, blockSize=7)
    if p0 is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    p0 = p0.reshape(-1, 2).astype(np.float32)
    H, W = src.shape
    xi = np.clip(np.round(p0[:, 0]).astype(int), 0, W - 1)
    yi = np.clip(np.round(p0[:, 1]).astype(int), 0, H - 1)
    init = p0 + flow[:, yi, xi].T.astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(src, tgt, p0, init.copy(), winSize=(win, win), maxLevel=levels,
                                         criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p0b, stb, _ = cv2.calcOpticalFlowPyrLK(tgt, src, p1, p0.copy(), winSize=(win, win), maxLevel=levels,
                                           criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    ok = (st.ravel() == 1) & (stb.ravel() == 1)
    ok &= np.linalg.norm(p0b - p0, axis=1) < fb_px
    ok &= np.linalg.norm(p1 - init, axis=1) < max_dev_px
    ok &= (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
    return p0[ok], p1[ok]


class KLTMethod:
    """``method(source (3, H, W), targets (N, 3, H, W), K (3, 3)) -> {"R", "t", "depth", "failed", "info"}``."""

    def __init__(self) -> None:
        self.model = fmnet.load(os.environ.get("FMD_WEIGHTS") or None)
        self.inner = FMDMethod(self.model)
        self.fb = float(os.environ.get("KLT_FB", 0.5))
        self.max_dev = float(os.environ.get("KLT_MAXDEV", 8.0))
        self.threshold = float(os.environ.get("KLT_THRESHOLD", 1.0))

    def __call__(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor) -> dict:
        from baselines.classic import ClassicFailure
        from fmnet.pipeline.auto import joint_pose

        out = self.inner(source, targets, K)
        if out.get("failed"):
            return out
        flows = out["info"]["flow"].numpy()
        R, t = out["R"].clone(), out["t"].clone()
        src = _grey(source)
        used = []
        for n in range(targets.shape[0]):
            p0, p1 = klt_tracks(src, _grey(targets[n]), flows[n], fb_px=self.fb, max_dev_px=self.max_dev)
            try:
                Rn, tn, inl, _ = joint_pose(p0, p1, K, self.threshold, 30, 0.3)
            except ClassicFailure as exc:
                used.append({"tracks": len(p0), "fallback": exc.reason})
                continue
            R[n], t[n] = Rn.float(), tn.float()
            used.append({"tracks": len(p0), "inliers": int(inl)})
        out["R"], out["t"] = R, t
        out["info"] = {**out["info"], "klt": used}
        return out
