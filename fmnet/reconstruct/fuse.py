"""Fusing the keyframes' depth maps into one point cloud with a multi-view depth-consistency filter.

A pixel of a keyframe becomes a point only when at least ``min_consistent`` other keyframes (among its
``neighbours`` nearest in the sequence on each side) see the point at the depth they measured themselves, within
``rel_tol`` of it: a depth that only one view supports (a floating point, an occlusion edge, a wrong match) is
dropped. Depth maps are loaded through a callback and at most ``2 * neighbours + 1`` are held at a time, so the
memory does not grow with the sequence.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["FusionConfig", "fuse_depth_maps"]

log = logging.getLogger("fmnet.reconstruct")


@dataclass(frozen=True)
class FusionConfig:
    """Options of :func:`fuse_depth_maps`.

    Attributes:
        neighbours: keyframes on each side a pixel is checked against.
        min_consistent: other keyframes that must agree (1: seen consistently by at least two views).
        rel_tol: agreement = ``|z - d| <= rel_tol * d`` between the point's depth ``z`` in the other view and that
            view's depth ``d`` at the pixel it projects to.
        stride: every ``stride``-th pixel in each direction becomes a candidate.
        max_points: at most this many points in the output (a regular subsample beyond).
    """

    neighbours: int = 2
    min_consistent: int = 2  # 2 of the 4 neighbours within 2%: docs/reconstruct.md measures 1 view / 5% beside it
    rel_tol: float = 0.02
    stride: int = 2
    max_points: int = 2_000_000

    def __post_init__(self) -> None:
        if self.neighbours < 1 or self.min_consistent < 1 or self.stride < 1:
            raise ValueError("fusion: neighbours, min_consistent and stride must be at least 1")
        if self.min_consistent > 2 * self.neighbours:
            raise ValueError(f"fusion: min_consistent {self.min_consistent} exceeds the {2 * self.neighbours} "
                             "neighbours checked")
        if not self.rel_tol > 0:
            raise ValueError(f"fusion: rel_tol must be positive, got {self.rel_tol}")


def fuse_depth_maps(load: Callable[[int], tuple[np.ndarray, np.ndarray | None]], K: np.ndarray,
                    cam2world: np.ndarray, config: FusionConfig | None = None
                    ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Points of the keyframes' depth maps that other keyframes confirm.

    Args:
        load: ``load(i) -> (depth (H, W) float, image (H, W, 3) uint8 or None)`` of keyframe ``i``, depth in the
            units of ``cam2world``, 0 = invalid.
        K: ``(3, 3)`` intrinsics of the depth maps' pixels.
        cam2world: ``(N, 4, 4)`` keyframe poses.
        config: the filter's options.

    Returns:
        ``(points (M, 3) float32 world, colors (M, 3) uint8, stats)``; ``stats`` has the candidate and kept counts
        per keyframe.

    Raises:
        ValueError: a ``K`` or pose array of the wrong shape, depth maps of different sizes.
    """
    config = config or FusionConfig()
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(cam2world, dtype=np.float64)
    if K.shape != (3, 3) or T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"fuse_depth_maps: K must be (3, 3) and cam2world (N, 4, 4), got {K.shape}, {T.shape}")
    n = T.shape[0]
    w2c = np.linalg.inv(T)
    cache: OrderedDict[int, tuple[np.ndarray, np.ndarray | None]] = OrderedDict()

    def get(i: int):
        if i not in cache:
            d, img = load(i)
            cache[i] = (np.asarray(d, dtype=np.float32), img)
            while len(cache) > 2 * config.neighbours + 1:
                cache.popitem(last=False)
        cache.move_to_end(i)
        return cache[i]

    pts_all, col_all, stats = [], [], {"candidates": [], "kept": []}
    Kinv = np.linalg.inv(K)
    shape = None
    for i in range(n):
        others = [j for j in range(max(0, i - config.neighbours), min(n, i + config.neighbours + 1)) if j != i]
        d, img = get(i)
        if shape is None:
            shape = d.shape
        elif d.shape != shape:
            raise ValueError(f"fuse_depth_maps: keyframe {i}'s depth is {d.shape}, the first one's {shape}")
        H, W = d.shape
        v, u = np.mgrid[0:H:config.stride, 0:W:config.stride]
        z = d[v, u]
        ok = z > 0
        u, v, z = u[ok], v[ok], z[ok].astype(np.float64)
        X = (np.stack([u, v, np.ones_like(u)], 1) @ Kinv.T) * z[:, None]
        Xw = X @ T[i, :3, :3].T + T[i, :3, 3]
        count = np.zeros(len(z), np.int32)
        for j in others:
            dj, _ = get(j)
            Xj = Xw @ w2c[j, :3, :3].T + w2c[j, :3, 3]
            zj = Xj[:, 2]
            front = zj > 1e-9
            p = Xj @ K.T
            uj = np.round(p[:, 0] / np.where(front, p[:, 2], 1.0)).astype(np.int64)
            vj = np.round(p[:, 1] / np.where(front, p[:, 2], 1.0)).astype(np.int64)
            inside = front & (uj >= 0) & (uj < W) & (vj >= 0) & (vj < H)
            dj_at = np.zeros(len(z), np.float64)
            dj_at[inside] = dj[vj[inside], uj[inside]]
            agree = inside & (dj_at > 0) & (np.abs(zj - dj_at) <= config.rel_tol * dj_at)
            count += agree
        keep = count >= config.min_consistent
        stats["candidates"].append(int(len(z)))
        stats["kept"].append(int(keep.sum()))
        pts_all.append(Xw[keep].astype(np.float32))
        if img is not None:
            col_all.append(np.asarray(img)[v[keep], u[keep]].astype(np.uint8))
        else:
            col_all.append(np.full((int(keep.sum()), 3), 200, np.uint8))
    points = np.concatenate(pts_all) if pts_all else np.zeros((0, 3), np.float32)
    colors = np.concatenate(col_all) if col_all else np.zeros((0, 3), np.uint8)
    if len(points) > config.max_points:
        sel = np.linspace(0, len(points) - 1, config.max_points).astype(np.int64)
        points, colors = points[sel], colors[sel]
    stats["points"] = int(len(points))
    log.info("fused %d points from %d keyframes (%d candidates)", len(points), n, sum(stats["candidates"]))
    return points, colors, stats
