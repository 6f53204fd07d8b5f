"""Does a smooth correction of the network's depth, fitted to the triangulated corner tracks, improve the depth?

An evaluation method for ``fmd eval --method depth_tracks:GtPoseTracks`` (``PYTHONPATH=bench``; weights in
``$FMD_WEIGHTS``, default the shipped file): ``FMD.predict`` given the true poses (as ``fmd-gtpose``), then the
corners of the source tracked into the first target from the network's flow (``fmnet.tracks_from_flow``),
triangulated with the true pose, and the log ratio of their depth to the network's fitted by a smooth field
(bilinear on a ``$DT_GRID`` x ``$DT_GRID`` grid, default 4, a second-difference penalty ``$DT_LAMBDA``, default 1,
three Cauchy-reweighted solves), which multiplies the network's depth. ``OwnPoseTracks``: the same with predict's
own (tracked) pose. Compare with ``fmd-gtpose`` / ``fmd`` records of the same sets (``bench/paired_compare.py``).
"""

from __future__ import annotations

import os

import torch
import torch.nn.functional as F

import fmnet
from fmnet.evaluate import FMDMethod
from fmnet.tracks import tracks_from_flow


def triangulate_tracks(src: torch.Tensor, tgt: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                       t: torch.Tensor) -> torch.Tensor:
    """Source depths ``(M,)`` of tracks ``src, tgt (M, 2)`` (pixels) with ``X_t = R X_s + t``: the least-squares
    ``z`` of ``x_t ~ z R x_s + t`` (NaN where the rays are parallel or the point is behind a camera)."""
    Ki = torch.linalg.inv(K.double())
    h1 = torch.cat([src.double(), torch.ones_like(src[:, :1]).double()], 1) @ Ki.T
    h2 = torch.cat([tgt.double(), torch.ones_like(tgt[:, :1]).double()], 1) @ Ki.T
    a = torch.linalg.cross(h2, h1 @ R.double().T)
    b = torch.linalg.cross(h2, t.double().expand_as(h2))
    z = -(a * b).sum(1) / (a * a).sum(1).clamp_min(1e-18)
    zt = z * (h1 @ R.double().T)[:, 2] + t.double()[2]
    ok = (a.norm(dim=1) > 1e-6) & (z > 0) & (zt > 0)
    return torch.where(ok, z, torch.full_like(z, float("nan")))


def smooth_log_correction(depth: torch.Tensor, pts: torch.Tensor, z: torch.Tensor, grid: int, lam: float
                          ) -> torch.Tensor:
    """``(H, W)`` factor ``exp(f)`` with ``f`` bilinear on a ``grid x grid`` lattice fitted to ``log(z / depth(pts))``."""
    H, W = depth.shape
    d = depth.double()
    xi, yi = pts[:, 0].round().long().clamp(0, W - 1), pts[:, 1].round().long().clamp(0, H - 1)
    r = torch.log(z / d[yi, xi].clamp_min(1e-9))
    ok = torch.isfinite(r)
    r, px, py = r[ok], pts[ok, 0].double(), pts[ok, 1].double()
    if len(r) < 4 * grid:
        return torch.ones_like(depth)
    r = r - r.median()  # the global scale is the triangulation scale's job (and the metric scales it away)
    gx, gy = px / max(W - 1, 1) * (grid - 1), py / max(H - 1, 1) * (grid - 1)
    ix, iy = gx.floor().clamp(0, grid - 2).long(), gy.floor().clamp(0, grid - 2).long()
    fx, fy = gx - ix, gy - iy
    A = torch.zeros(len(r), grid * grid, dtype=torch.float64)
    rows = torch.arange(len(r))
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        A[rows, (iy + dy) * grid + (ix + dx)] += w
    Lrows = []
    for j in range(grid):
        for i in range(grid):
            for (a, b) in (((i - 1, j), (i + 1, j)), ((i, j - 1), (i, j + 1))):
                if 0 <= a[0] < grid and 0 <= b[0] < grid and 0 <= a[1] < grid and 0 <= b[1] < grid:
                    row = torch.zeros(grid * grid, dtype=torch.float64)
                    row[a[1] * grid + a[0]] += 1
                    row[b[1] * grid + b[0]] += 1
                    row[j * grid + i] -= 2
                    Lrows.append(row)
    L = torch.stack(Lrows) if Lrows else torch.zeros(1, grid * grid, dtype=torch.float64)
    w = torch.ones_like(r)
    for _ in range(3):
        Aw = A * w[:, None]
        c = torch.linalg.solve(A.T @ Aw + lam * len(r) / grid ** 2 * (L.T @ L) + 1e-6 * torch.eye(grid * grid,
                               dtype=torch.float64), Aw.T @ r)
        res = r - A @ c
        s2 = (res.abs().median() * 1.4826).clamp_min(1e-3) ** 2
        w = 1.0 / (1.0 + res ** 2 / s2)
    field = F.interpolate(c.reshape(1, 1, grid, grid), size=(H, W), mode="bilinear", align_corners=True)[0, 0]
    return torch.exp(field).to(depth.dtype)


class _Tracks(FMDMethod):
    def __init__(self, gt_pose: bool) -> None:
        super().__init__(fmnet.load(os.environ.get("FMD_WEIGHTS") or None), gt_pose=gt_pose)
        self.grid = int(os.environ.get("DT_GRID", 4))
        self.lam = float(os.environ.get("DT_LAMBDA", 1.0))

    def __call__(self, source, targets, K, T_tgt_src=None):
        out = super().__call__(source, targets, K, T_tgt_src) if self.uses_gt_pose else super().__call__(
            source, targets, K)
        if out.get("failed") or out.get("depth") is None:
            return out
        flow = out["info"]["flow"][0]
        R, t = (T_tgt_src[0, :3, :3], T_tgt_src[0, :3, 3]) if self.uses_gt_pose else (out["R"][0], out["t"][0])
        tr = tracks_from_flow(source, targets[0], flow)
        if len(tr.src) >= 16:
            z = triangulate_tracks(tr.src, tr.tgt, K, R, t)
            out["depth"] = out["depth"] * smooth_log_correction(out["depth"], tr.src, z, self.grid, self.lam)
        return out


class GtPoseTracks(_Tracks):
    def __init__(self) -> None:
        super().__init__(gt_pose=True)


class OwnPoseTracks(_Tracks):
    def __init__(self) -> None:
        super().__init__(gt_pose=False)
