"""Linear (DLT) two-view triangulation of matched pixels."""

from __future__ import annotations

import torch


def normalized_from_pixels(pts: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixels ``(N, 2)`` -> normalised camera coordinates ``(N, 2)`` (``K^-1 [u, v, 1]``, z dropped)."""
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (pts[:, 1] - cy) / fy
    x = (pts[:, 0] - cx - s * y) / fx
    return torch.stack([x, y], dim=1)


def triangulate_matches(pts_src: torch.Tensor, pts_tgt: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                        t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Triangulate matches of a source camera ``[I | 0]`` and a target camera ``[R | t]`` by the DLT.

    Args:
        pts_src: ``(N, 2)`` source pixels.
        pts_tgt: ``(N, 2)`` target pixels.
        K: ``(3, 3)`` intrinsics shared by both views.
        R: ``(3, 3)`` rotation of ``T_tgt_src``.
        t: ``(3,)`` translation of ``T_tgt_src``.

    Returns:
        ``(X (N, 3), finite (N,) bool)``: points in the source frame; ``finite`` is False for points at infinity
        (homogeneous weight ~ 0) and for every point when ``t = 0``; their ``X`` is the source ray at a large depth.
    """
    xs = normalized_from_pixels(pts_src, K)
    xt = normalized_from_pixels(pts_tgt, K)
    dt = pts_src.dtype
    P1 = torch.eye(3, 4, dtype=dt)
    P2 = torch.cat([R.to(dt), t.to(dt).reshape(3, 1)], dim=1)
    A = torch.stack([
        xs[:, 0:1] * P1[2] - P1[0],
        xs[:, 1:2] * P1[2] - P1[1],
        xt[:, 0:1] * P2[2] - P2[0],
        xt[:, 1:2] * P2[2] - P2[1],
    ], dim=1)  # (N, 4, 4)
    A = A / A.norm(dim=2, keepdim=True).clamp(min=1e-12)
    _, _, Vh = torch.linalg.svd(A)
    Xh = Vh[:, -1, :]
    w = Xh[:, 3]
    finite = w.abs() > 1e-9 * Xh[:, :3].norm(dim=1)
    if float(t.norm()) < 1e-12:  # no baseline: the DLT returns the shared camera centre; nothing is observable
        finite = torch.zeros_like(finite)
    safe_w = torch.where(finite, w, torch.ones_like(w))
    X = Xh[:, :3] / safe_w[:, None]
    far = torch.cat([xs, torch.ones_like(xs[:, :1])], dim=1) * 1e6
    X = torch.where(finite[:, None], X, far)
    return X, finite
