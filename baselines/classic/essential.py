"""Essential matrix from the fundamental matrix and K, and its decomposition into R, t by cheirality."""

from __future__ import annotations

import torch

from baselines.classic.triangulation import triangulate_matches


def essential_from_fundamental_k(F: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """``E = K^T F K`` projected onto the essential manifold (singular values ``(1, 1, 0)``).

    Args:
        F: ``(3, 3)`` fundamental matrix, ``[x_t, 1]^T F [x_s, 1] = 0``.
        K: ``(3, 3)`` intrinsics shared by both views.

    Returns:
        ``(3, 3)`` essential matrix with unit Frobenius-scale singular values.
    """
    E = K.T @ F @ K
    U, _, Vh = torch.linalg.svd(E)
    return U @ torch.diag(torch.tensor([1.0, 1.0, 0.0], dtype=E.dtype)) @ Vh


def pose_candidates_from_essential(E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The four ``(R, t)`` decompositions of an essential matrix.

    Args:
        E: ``(3, 3)`` essential matrix.

    Returns:
        ``(Rs (4, 3, 3), ts (4, 3))`` with unit translations.
    """
    U, _, Vh = torch.linalg.svd(E)
    if torch.det(U) < 0:
        U = -U
    if torch.det(Vh) < 0:
        Vh = -Vh
    W = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=E.dtype)
    R1 = U @ W @ Vh
    R2 = U @ W.T @ Vh
    u3 = U[:, 2] / U[:, 2].norm()
    Rs = torch.stack([R1, R1, R2, R2])
    ts = torch.stack([u3, -u3, u3, -u3])
    return Rs, ts


def pose_from_essential(E: torch.Tensor, K: torch.Tensor, pts_src: torch.Tensor,
                        pts_tgt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Pick the decomposition of ``E`` that puts the most triangulated matches in front of both cameras.

    Args:
        E: ``(3, 3)`` essential matrix.
        K: ``(3, 3)`` intrinsics.
        pts_src: ``(N, 2)`` source pixels (inliers).
        pts_tgt: ``(N, 2)`` target pixels.

    Returns:
        ``(R (3, 3), t (3,), n_front)``: the chosen motion ``T_tgt_src`` and the number of points in front.
    """
    Rs, ts = pose_candidates_from_essential(E)
    best = (Rs[0], ts[0], -1)
    for R, t in zip(Rs, ts):
        X, finite = triangulate_matches(pts_src, pts_tgt, K, R, t)
        z_src = X[:, 2]
        z_tgt = (X @ R.T + t)[:, 2]
        n_front = int(((z_src > 0) & (z_tgt > 0) & finite).sum())
        if n_front > best[2]:
            best = (R, t, n_front)
    return best
