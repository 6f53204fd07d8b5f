"""The normalised 8-point algorithm on batches of correspondence sets, and the Sampson error of a fit.

Both wrap kornia's epipolar geometry (``find_fundamental`` does Hartley normalisation and the rank-2 projection);
they are batched so a RANSAC loop can solve hundreds of minimal samples in one call.
"""

from __future__ import annotations

import torch
from kornia.geometry.epipolar import find_fundamental, sampson_epipolar_distance


def fundamental_from_matches(pts_src: torch.Tensor, pts_tgt: torch.Tensor,
                             weights: torch.Tensor | None = None) -> torch.Tensor:
    """Fit fundamental matrices to batches of correspondences by the normalised (weighted) 8-point algorithm.

    Args:
        pts_src: ``(B, N, 2)`` source pixels, ``N >= 8``.
        pts_tgt: ``(B, N, 2)`` target pixels.
        weights: optional ``(B, N)`` non-negative weights of each correspondence's equation.

    Returns:
        ``(B, 3, 3)`` rank-2 matrices with ``[x_t, 1]^T F [x_s, 1] = 0``; a degenerate sample may give
        non-finite entries (callers drop those).
    """
    return find_fundamental(pts_src, pts_tgt, weights=weights, method="8POINT")


def sampson_error_sq(pts_src: torch.Tensor, pts_tgt: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    """Squared Sampson distance (pixels^2) of correspondences under fundamental matrices.

    Args:
        pts_src: ``(B, N, 2)`` or ``(N, 2)`` source pixels.
        pts_tgt: same shape as ``pts_src``, target pixels.
        F: ``(B, 3, 3)`` fundamental matrices (``B`` broadcasts against the points).

    Returns:
        ``(B, N)`` squared distances; non-finite F rows give ``inf``.
    """
    if pts_src.ndim == 2:
        pts_src = pts_src[None]
        pts_tgt = pts_tgt[None]
    if pts_src.shape[0] != F.shape[0]:
        pts_src = pts_src.expand(F.shape[0], -1, -1)
        pts_tgt = pts_tgt.expand(F.shape[0], -1, -1)
    err = sampson_epipolar_distance(pts_src, pts_tgt, F, squared=True)
    return torch.where(torch.isfinite(err), err, torch.full_like(err, float("inf")))


def sampson_gradient_norm_sq(pts_src: torch.Tensor, pts_tgt: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    """Squared norm of the gradient of the epipolar constraint, the Sampson denominator.

    Args:
        pts_src: ``(N, 2)`` source pixels.
        pts_tgt: ``(N, 2)`` target pixels.
        F: ``(3, 3)`` fundamental matrix.

    Returns:
        ``(N,)`` values ``(F x_s)_1^2 + (F x_s)_2^2 + (F^T x_t)_1^2 + (F^T x_t)_2^2``.
    """
    xs = torch.cat([pts_src, torch.ones_like(pts_src[:, :1])], dim=1)
    xt = torch.cat([pts_tgt, torch.ones_like(pts_tgt[:, :1])], dim=1)
    fx = xs @ F.T
    ftx = xt @ F
    return fx[:, 0] ** 2 + fx[:, 1] ** 2 + ftx[:, 0] ** 2 + ftx[:, 1] ** 2
