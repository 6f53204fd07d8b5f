"""The rotation-only (pure-rotation, "panoramic") model of two views, for model selection against the essential one.

Under a pure rotation every correspondence satisfies ``x2 ~ R x1`` (calibrated, homogeneous), whatever the depth:
the translation, and with it the depth, is unobservable. When the best rotation explains the correspondences about
as well as the best essential matrix, a two-view estimate must say so instead of returning a confident unit
translation (COLMAP's two-view geometry makes the same homography-versus-essential choice).
"""

from __future__ import annotations

from typing import Optional

import torch

from ._amp import autocast_geometry
from ._ops import vector_norm

__all__ = ["rotation_from_correspondences", "rotation_transfer_error"]


def _bearing(x: torch.Tensor) -> torch.Tensor:
    h = torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)
    return h / vector_norm(h, -1, keepdim=True)


def _kabsch(b1: torch.Tensor, b2: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``(B, 3, 3)`` rotation minimising ``sum w |b2 - R b1|^2`` (weighted Kabsch, det = +1)."""
    M = (w[..., None] * b2).transpose(-2, -1) @ b1  # (B, 3, 3)
    U: torch.Tensor
    Vh: torch.Tensor
    U, _, Vh = torch.linalg.svd(M)  # (torch.linalg is not annotated)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    return U @ D @ Vh


@autocast_geometry
def rotation_transfer_error(x1: torch.Tensor, x2: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Transfer error of calibrated correspondences under the rotation-only model ``x2 ~ R x1``.

    Args:
        x1: ``(B, N, 2)`` calibrated source points (``K^-1`` applied).
        x2: ``(B, N, 2)`` calibrated target points.
        R: ``(B, 3, 3)`` rotation of ``T_tgt_src``.

    Returns:
        ``(B, N)`` distance between ``x2`` and the image of ``R x1`` in calibrated units (multiply by the focal
        length for pixels); points that ``R`` turns behind the target camera get a large finite value (1e6).
    """
    p = _bearing(x1) @ R.to(x1.dtype).transpose(-2, -1)
    z = p[..., 2:]
    front = z > 1e-9
    proj = p[..., :2] / torch.where(front, z, torch.ones_like(z))
    err = vector_norm(proj - x2, -1)
    return torch.where(front[..., 0] & torch.isfinite(err), err, torch.full_like(err, 1e6))


@autocast_geometry
def rotation_from_correspondences(x1: torch.Tensor, x2: torch.Tensor, weights: Optional[torch.Tensor] = None,
                                  iterations: int = 4, sigma: float = 1e-3) -> torch.Tensor:
    """The pure rotation that best explains calibrated correspondences (robust weighted Kabsch on bearings).

    IRLS with Cauchy weights on the transfer error; the scale is the weighted median error of the previous solve,
    kept above ``sigma``.

    Args:
        x1: ``(B, N, 2)`` calibrated source points.
        x2: ``(B, N, 2)`` calibrated target points.
        weights: optional ``(B, N)`` non-negative confidences (0 = ignore).
        iterations: robust re-solves after the first (0 = plain least squares on the bearings).
        sigma: least robust scale in calibrated units (about 1 px / focal length).

    Returns:
        ``(B, 3, 3)`` rotation ``R`` with ``x2 ~ R x1`` (float64 inputs give float64).
    """
    if x1.dim() != 3 or x1.shape[-1] != 2 or x1.shape != x2.shape:
        raise ValueError(f"x1 and x2 must both be (B, N, 2), got {tuple(x1.shape)} and {tuple(x2.shape)}")
    if weights is not None and tuple(weights.shape) != tuple(x1.shape[:2]):
        raise ValueError(f"weights must be (B, N) = {tuple(x1.shape[:2])}, got {tuple(weights.shape)}")
    dt = torch.float64
    a, b = x1.to(dt), x2.to(dt)
    w0 = torch.ones(a.shape[:2], dtype=dt, device=a.device) if weights is None else weights.to(dt).clamp_min(0)
    b1, b2 = _bearing(a), _bearing(b)
    R = _kabsch(b1, b2, w0)
    for _ in range(iterations):
        err = rotation_transfer_error(a, b, R)
        xs, i = err.sort(dim=1)
        ws = w0.gather(1, i).cumsum(1)
        k = (ws < 0.5 * ws[:, -1:]).sum(1, keepdim=True).clamp(max=err.shape[1] - 1)
        scale = xs.gather(1, k).clamp_min(sigma)
        R = _kabsch(b1, b2, w0 / (1.0 + (err / scale) ** 2))
    return R.to(x1.dtype if x1.dtype in (torch.float32, torch.float64) else torch.float32)
