"""The pose re-solved by PnP from predict's own depth and flow, against predict's own pose (a negative result).

For each held-out real pair of the teacher split (at the frames' own size through ``predict``'s working size), the
network's depth back-projects a grid of source pixels (every 8th) and its flow gives where they land in the target;
OpenCV's ``solvePnPRansac`` (EPnP, 1 px, 500 iterations) and ``solvePnPRefineLM`` on its inliers solve the pose.
Prints the median own rotation / translation error (deg) of both and on how many pairs PnP's translation is the
better one. The depth network's input is the triangulation with the network's pose, so its depth carries that
pose's error: the question is whether its learned cues correct it.

Usage::

    OMP_NUM_THREADS=1 python bench/pose_pnp.py [WEIGHTS]            # about 2 minutes on one core
"""

from __future__ import annotations

import logging
import sys

import cv2
import numpy as np
import torch

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset

REAL = "../shared/data/real"
SETS = (("7scenes", (640, 480)), ("hololens", (540, 360)), ("kitti", (1241, 376)), ("tum_xyz", (640, 480)))


def errors(R: np.ndarray, t: np.ndarray, T: torch.Tensor) -> tuple[float, float]:
    return (float(fmgeo.rotation_error_deg(torch.as_tensor(R)[None].double(), T[:3, :3][None])),
            float(fmgeo.translation_error_deg(torch.as_tensor(t).reshape(1, 3).double(), T[:3, 3][None])))


def pnp_pose(depth: np.ndarray, flow: np.ndarray, K: np.ndarray, step: int = 8):
    H, W = depth.shape
    ys, xs = (g.ravel() for g in np.mgrid[0:H:step, 0:W:step])
    z = depth[ys, xs]
    ok = (z > 0) & np.isfinite(z)
    x1 = np.stack([xs, ys], 1)[ok].astype(np.float64)
    x2 = x1 + np.stack([flow[0, ys, xs], flow[1, ys, xs]], 1)[ok]
    X = (np.linalg.inv(K) @ np.c_[x1, np.ones(len(x1))].T).T * z[ok, None]
    found, rv, tv, inliers = cv2.solvePnPRansac(X, x2, K, None, reprojectionError=1.0, iterationsCount=500,
                                                flags=cv2.SOLVEPNP_EPNP)
    if not found:
        return None
    if inliers is not None and len(inliers) >= 6:
        rv, tv = cv2.solvePnPRefineLM(X[inliers[:, 0]], x2[inliers[:, 0]], K, None, rv, tv)
    return cv2.Rodrigues(rv)[0], tv.ravel()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(1)
    model = fmnet.load(argv[0] if argv else None)
    print("| set | pairs | own pose: rot / trans (deg) | PnP from own depth + flow | PnP translation lower |")
    print("|---|---|---|---|---|")
    for name, size in SETS:
        ds = make_dataset("teacher", REAL, num_views=2, size=size, split="val", only=[name],
                          cache_dir="runs/teacher_cache", progress=False)
        rows = []
        for i in range(len(ds)):
            s = ds[i]
            T = s["T_tgt_src"][0].double()
            with torch.no_grad():
                r = model.predict(s["source"][None], s["targets"][None], s["K"][None])
            own = errors(r.R[0, 0].double().numpy(), r.t[0, 0].double().numpy(), T)
            p = pnp_pose(r.depth[0, 0].numpy(), r.flows[0, 0].numpy(), s["K"].double().numpy())
            rows.append(own + (errors(*p, T) if p is not None else (np.nan, np.nan)))
        a = np.array(rows)
        print(f"| {name} | {len(a)} | {np.nanmedian(a[:, 0]):.2f} / {np.nanmedian(a[:, 1]):.1f} | "
              f"{np.nanmedian(a[:, 2]):.2f} / {np.nanmedian(a[:, 3]):.1f} | {int((a[:, 3] < a[:, 1]).sum())} |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
