"""Chaining pair poses into one trajectory with one scale.

Each keyframe pair ``(k, k+1)`` comes from the pipeline with its own unit (``|t| = 1``, its depth in the same
unit). :func:`scale_from_overlap` brings pair ``k`` into the model's scale: the depth of keyframe ``k`` that the
previous pair gave (already in the model's scale), carried into keyframe ``k``'s camera and compared pixel by pixel
with this pair's depth of keyframe ``k``; the median ratio is the scale. :class:`ChainedTrajectory` composes the
scaled pair poses into camera-to-world poses (world = the first keyframe's camera).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

__all__ = ["scale_from_overlap", "scale_from_points", "two_view_depths", "ChainedTrajectory"]

log = logging.getLogger("fmnet.reconstruct")


def _pixels(depth: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    H, W = depth.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    z = depth[v, u]
    ok = np.isfinite(z) & (z > 0)
    return u[ok].astype(np.float64), v[ok].astype(np.float64), z[ok].astype(np.float64)


def scale_from_overlap(depth_model: np.ndarray, K: np.ndarray, T_cur_prev: np.ndarray, depth_pair: np.ndarray,
                       stride: int = 4, min_points: int = 200) -> tuple[float | None, int]:
    """The scale of a new pair's depth from its overlap with the model so far.

    Args:
        depth_model: ``(H, W)`` depth of the previous keyframe in the model's scale (0 = invalid).
        K: ``(3, 3)`` intrinsics of both depth maps' pixels.
        T_cur_prev: ``(4, 4)`` pose of the previous keyframe in the current one's camera, model scale
            (``X_cur = R X_prev + t``).
        depth_pair: ``(H, W)`` the new pair's depth of the current keyframe in the pair's own unit.
        stride: every ``stride``-th pixel of ``depth_model`` is used.
        min_points: with fewer overlapping pixels the scale is not determined.

    Returns:
        ``(scale, n)``: ``scale * depth_pair`` is in the model's scale (None when fewer than ``min_points``
        pixels overlap), and the number of overlapping pixels.

    Raises:
        ValueError: depth maps of different shapes, a ``K`` or ``T`` of the wrong shape.
    """
    if depth_model.shape != depth_pair.shape or depth_model.ndim != 2:
        raise ValueError(f"scale_from_overlap: depth maps must be (H, W) of one size, got {depth_model.shape} "
                         f"and {depth_pair.shape}")
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_cur_prev, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"scale_from_overlap: K must be (3, 3) and T (4, 4), got {K.shape} and {T.shape}")
    u, v, z = _pixels(depth_model, stride)
    X = (np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(K).T) * z[:, None]
    Xc = X @ T[:3, :3].T + T[:3, 3]
    front = Xc[:, 2] > 1e-9
    Xc = Xc[front]
    p = Xc @ K.T
    uc, vc = np.round(p[:, 0] / p[:, 2]).astype(np.int64), np.round(p[:, 1] / p[:, 2]).astype(np.int64)
    H, W = depth_pair.shape
    inside = (uc >= 0) & (uc < W) & (vc >= 0) & (vc < H)
    d = np.zeros(len(Xc))
    d[inside] = depth_pair[vc[inside], uc[inside]]
    ok = inside & (d > 0) & np.isfinite(d)
    n = int(ok.sum())
    if n < min_points:
        return None, n
    return float(np.median(Xc[ok, 2] / d[ok])), n


def scale_from_points(z_model: np.ndarray, z_pair: np.ndarray, min_points: int = 20) -> tuple[float | None, int]:
    """The scale from sparse depths of the same points: ``median(z_model / z_pair)`` (None with too few)."""
    z_model, z_pair = np.asarray(z_model, np.float64), np.asarray(z_pair, np.float64)
    ok = np.isfinite(z_model) & np.isfinite(z_pair) & (z_model > 0) & (z_pair > 0)
    n = int(ok.sum())
    return (float(np.median(z_model[ok] / z_pair[ok])) if n >= min_points else None), n


def two_view_depths(pts_a: np.ndarray, pts_b: np.ndarray, K: np.ndarray, T_b_a: np.ndarray,
                    min_angle_deg: float = 1.0, max_error_px: float = 2.0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depths of matched pixels in both cameras of a pair, triangulated (midpoint of the rays) with its pose.

    The depths are in the units of the pose's translation: triangulated with a pair's unit-length pose, the ratio
    of the model's depth of the same keypoints to them is the pair's scale (:func:`scale_from_points`), from
    geometry alone (the three-view scale of visual odometry), where the network's depth may be off in scale from
    one pair to the next (docs/reconstruct.md, "KITTI's chained trajectory").

    Args:
        pts_a: ``(N, 2)`` pixels in camera ``a``; ``pts_b``: ``(N, 2)`` the matching pixels in camera ``b``.
        K: ``(3, 3)`` intrinsics of both.
        T_b_a: ``(4, 4)`` ``X_b = R X_a + t``.
        min_angle_deg: a point whose rays meet at a smaller angle is not kept (its depth is not determined).
        max_error_px: nor one that reprojects farther than this from either pixel.

    Returns:
        ``(z_a (N,), z_b (N,), ok (N,) bool)``: the depths in each camera and the points kept (in front of both
        cameras, the angle and the reprojection error within the limits).

    Raises:
        ValueError: pixels that are not ``(N, 2)`` of one ``N``, a ``K`` or ``T`` of the wrong shape.
    """
    a, b = np.asarray(pts_a, np.float64), np.asarray(pts_b, np.float64)
    K, T = np.asarray(K, np.float64), np.asarray(T_b_a, np.float64)
    if a.ndim != 2 or a.shape[1:] != (2,) or b.shape != a.shape:
        raise ValueError(f"two_view_depths: pixels must be (N, 2) and (N, 2), got {a.shape} and {b.shape}")
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"two_view_depths: K must be (3, 3) and T (4, 4), got {K.shape} and {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    Kinv = np.linalg.inv(K)
    ra = np.c_[a, np.ones(len(a))] @ Kinv.T  # rays of a (z = 1), in a's camera
    rb = (np.c_[b, np.ones(len(b))] @ Kinv.T) @ R  # rays of b, rotated into a's camera
    cb = -R.T @ t  # b's centre in a's camera
    # the ray parameters closest to each other: la ra - lb rb = cb, least squares
    a11, a12, a22 = (ra * ra).sum(1), -(ra * rb).sum(1), (rb * rb).sum(1)
    b1, b2 = ra @ cb, -(rb @ cb)
    det = a11 * a22 - a12 * a12
    with np.errstate(divide="ignore", invalid="ignore"):
        la = (a22 * b1 - a12 * b2) / det
        lb = (a11 * b2 - a12 * b1) / det
        X = 0.5 * (ra * la[:, None] + cb + rb * lb[:, None])
        Xb = X @ R.T + t
        va, vb = X, X - cb
        cos = (va * vb).sum(1) / (np.linalg.norm(va, axis=1) * np.linalg.norm(vb, axis=1))
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        pa, pb = X @ K.T, Xb @ K.T
        err = np.maximum(np.linalg.norm(pa[:, :2] / pa[:, 2:] - a, axis=1),
                         np.linalg.norm(pb[:, :2] / pb[:, 2:] - b, axis=1))
    ok = ((la > 0) & (lb > 0) & (X[:, 2] > 0) & (Xb[:, 2] > 0) & (angle >= min_angle_deg) & (err <= max_error_px)
          & np.isfinite(err))
    return X[:, 2], Xb[:, 2], ok


@dataclass
class ChainedTrajectory:
    """Camera-to-world poses of the keyframes, built pair by pair (world = the first keyframe's camera).

    Attributes:
        cam2world: the poses so far, ``(4, 4)`` float64 each.
        scales: per pair, the factor that took its unit to the model's scale.
        scale_sources: per pair, where its scale came from (``"first pair"``, ``"depth overlap (n px)"``, ...).
    """

    cam2world: list = field(default_factory=lambda: [np.eye(4)])
    scales: list = field(default_factory=list)
    scale_sources: list = field(default_factory=list)

    def add_pair(self, T_next_cur: np.ndarray, scale: float, source: str) -> np.ndarray:
        """Append the next keyframe from the pose of the last one in its camera, in its pair's unit.

        Args:
            T_next_cur: ``(4, 4)`` ``X_next = R X_cur + t`` in the pair's unit.
            scale: the pair's unit in the model's scale.
            source: where ``scale`` came from, for the summary.

        Returns:
            The new keyframe's ``(4, 4)`` camera-to-world pose.
        """
        T = np.array(T_next_cur, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all() or not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"add_pair: a finite (4, 4) pose and a positive scale are needed, got {T.shape}, "
                             f"{scale}")
        T[:3, 3] *= scale
        c2w = self.cam2world[-1] @ np.linalg.inv(T)
        self.cam2world.append(c2w)
        self.scales.append(float(scale))
        self.scale_sources.append(source)
        return c2w

    def as_array(self) -> np.ndarray:
        """``(N, 4, 4)`` poses."""
        return np.stack(self.cam2world)
