"""First-order uncertainty of a relative pose solved from correspondences: the sandwich covariance of the Sampson
error at the solution.

At a pose ``(R, t)`` that minimises the robustly weighted Sampson error (what :func:`fmgeo.refine_pose_sampson` and
the network's pose heads converge to), the pose's covariance to first order is Huber's for an M-estimator,
``s^2 A^-1 M A^-1`` with ``A = sum_i w_i J_i J_i^T``, ``M = sum_i w_i^2 J_i J_i^T`` (the weighted least-squares
sandwich of the confidences ``w_i``) and ``s^2 = mean(psi(r)^2) / mean(psi'(r))^2`` from the Cauchy loss's influence
function ``psi`` of the Sampson residuals ``r_i`` (``J_i`` their Jacobians): no noise level is assumed, and
outliers count as little as they do in the solve;
over the five degrees of freedom of the refinement (a left rotation increment, the unit translation moved in its
tangent plane). Its root traces are the RMS angular errors to expect, in degrees.

It assumes independent correspondence errors. The errors of a dense flow are correlated over neighbouring pixels,
so from a flow field this underestimates the spread by about the square root of the pixels per independent error;
:class:`fmnet.FMD` scales it by factors measured on generated scenes (``fmnet.model.POSE_SIGMA_FACTORS``).
Where the correspondences do not determine a direction (a pure rotation leaves the translation free) the
covariance is large but finite and the translation's sigma is capped at 180 degrees.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import torch

from ._checks import check_correspondences
from ._ops import vector_norm
from .degeneracy import check_flow_weights, strided_correspondences
from .essential import _points_cf, _robust_s2, _sampson_jacobian, _skew, _weighted_median

__all__ = ["PoseUncertainty", "pose_covariance", "pose_uncertainty_from_flow"]


class PoseUncertainty(NamedTuple):
    """First-order uncertainty of ``T_tgt_src``.

    Attributes:
        covariance: ``(B, 5, 5)`` float64 over (left rotation increment in radians (3), the unit translation's
            move in its tangent plane (2)).
        rotation_sigma_deg: ``(B,)`` RMS rotation error to expect, degrees (``sqrt(trace)`` of the rotation block).
        translation_sigma_deg: ``(B,)`` RMS angle between the estimated and the true translation direction to
            expect, degrees, at most 180.
    """

    covariance: torch.Tensor
    rotation_sigma_deg: torch.Tensor
    translation_sigma_deg: torch.Tensor


def pose_covariance(x1: torch.Tensor, x2: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                    weights: Optional[torch.Tensor] = None, sigma: float | torch.Tensor = 1e-3) -> PoseUncertainty:
    """Sandwich covariance of a pose at the robustly weighted Sampson optimum of calibrated correspondences.

    Args:
        x1: ``(B, N, 2)`` calibrated source points ``(K^-1 [x, 1])_xy``, ``N >= 8``.
        x2: ``(B, N, 2)`` calibrated target points.
        R: ``(B, 3, 3)`` rotation of ``T_tgt_src``; t: ``(B, 3)`` its translation (any non-zero length).
        weights: ``(B, N)`` non-negative confidences (None = all 1), multiplied by the Cauchy weights of the
            residuals as in :func:`fmgeo.refine_pose_sampson` (scale: the weighted median squared residual, at least
            ``sigma**2``).
        sigma: least robust scale in calibrated units (float or ``(B,)``).

    Returns:
        :class:`PoseUncertainty` (float64 covariance; sigmas in the dtype of ``x1``). No graph is recorded.
    """
    check_correspondences(x1, x2, weights, 8, "the pose covariance needs")
    B = x1.shape[0]
    for name, x, shape in (("R", R, (B, 3, 3)), ("t", t, (B, 3))):
        if not isinstance(x, torch.Tensor) or tuple(x.shape) != shape:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name} must be {shape}, got {got}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} contains non-finite values")
    if bool((vector_norm(t.detach().double(), -1) < 1e-12).any()):
        raise ValueError("t must be non-zero (a direction of translation)")
    with torch.no_grad(), torch.autocast(device_type=x1.device.type, enabled=False):
        h1, h2, w = _points_cf(x1.detach(), x2.detach(), None if weights is None else weights.detach())
        # non-finite points (a flow that left the float range) count for nothing, and must not turn sums into NaN
        bad = ~(torch.isfinite(h1).all(1) & torch.isfinite(h2).all(1) & torch.isfinite(w))
        if bool(bad.any()):
            h1, h2 = h1.masked_fill(bad[:, None], 0.0), h2.masked_fill(bad[:, None], 0.0)
            h1[:, 2], h2[:, 2] = 1.0, 1.0
            w = w.masked_fill(bad, 0.0)
        Rd = R.detach().double()
        td = t.detach().double()
        td = td / vector_norm(td, -1, keepdim=True)
        eye3 = torch.eye(3, dtype=Rd.dtype, device=Rd.device)
        basis = torch.cat([eye3[None], _skew(eye3)], dim=0)
        phi = (h2[:, :, None] * h1[:, None, :]).flatten(1, 2)
        r, J, _, _ = _sampson_jacobian(phi, h1, h2, Rd, td, basis)
        scale = torch.maximum(_weighted_median(r * r, w), _robust_s2(sigma, h1).expand_as(r[:, :1]))
        # Cauchy: psi(r) = r / (1 + u), psi'(r) = (1 - u) / (1 + u)^2 with u = r^2 / scale. Huber's covariance of an
        # M-estimator: mean(psi^2) / mean(psi')^2 in place of the noise variance (the per-point psi' would make the
        # Hessian indefinite wherever residuals exceed the scale; its mean stays positive), around the weighted
        # least-squares sandwich of the confidences
        u = r * r / scale
        ws = w.sum(1).clamp_min(1e-300)
        m2 = (w * (r / (1.0 + u)) ** 2).sum(1) / ws
        m1 = ((w * (1.0 - u) / (1.0 + u) ** 2).sum(1) / ws).clamp_min(1e-3)
        A = (J * w[:, None]) @ J.transpose(1, 2)
        G = J * w[:, None]
        M = (G @ G.transpose(1, 2)) * (m2 / m1 ** 2)[:, None, None]
        # A^-1 by its eigen-decomposition, the smallest eigenvalues held at 1e-12 of the largest: a direction the
        # correspondences do not constrain gets a large, finite variance instead of inf / nan
        lam, V = torch.linalg.eigh(0.5 * (A + A.transpose(1, 2)))
        lam_c = lam.clamp_min(1e-12 * lam[:, -1:].clamp_min(1e-300))
        Ainv = (V / lam_c[:, None]) @ V.transpose(1, 2)
        cov = Ainv @ M @ Ainv
        cov = 0.5 * (cov + cov.transpose(1, 2))
        diag = torch.diagonal(cov, dim1=1, dim2=2).clamp_min(0.0)
        rot = torch.rad2deg(diag[:, :3].sum(1).sqrt()).clamp(max=180.0)
        trans = torch.rad2deg(diag[:, 3:].sum(1).sqrt()).clamp(max=180.0)
        # a direction the correspondences leave (nearly) free, e.g. the translation of an exact pure rotation, or
        # too few weighted points: no first-order spread to speak of, the block it lies in is undetermined
        free = lam[:, 0] < 1e-9 * lam[:, -1].clamp_min(1e-300)
        in_t = V[:, 3:, 0].pow(2).sum(1) > 0.5
        few = w.sum(1) < 8
        full = torch.full_like(rot, 180.0)
        rot = torch.where(few | (free & ~in_t) | ~torch.isfinite(rot), full, rot)
        trans = torch.where(few | (free & in_t) | ~torch.isfinite(trans), full, trans)
    dt = x1.dtype if x1.is_floating_point() else torch.float32
    return PoseUncertainty(cov, rot.to(dt), trans.to(dt))


def pose_uncertainty_from_flow(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                               weights: Optional[torch.Tensor] = None, sigma_px: float = 1.0,
                               max_points: int = 4096) -> PoseUncertainty:
    """:func:`pose_covariance` of a dense flow field (every pixel a correspondence, as :func:`fmgeo.pose_from_flow`).

    Pixels whose target ``x + w`` leaves the image get weight 0; a regular stride keeps about ``max_points``.

    Args:
        flow: ``(B, 2, H, W)`` source -> target flow in pixels.
        K: ``(B, 3, 3)`` intrinsics of ``(H, W)``.
        R: ``(B, 3, 3)``, ``t``: ``(B, 3)`` the pose solved from the flow.
        weights: optional ``(B, 1, H, W)`` confidences.
        sigma_px: least robust scale in pixels (converted with the mean focal length).
        max_points: about how many pixels to use (0 = all).

    Returns:
        :class:`PoseUncertainty`, treating the pixels' errors as independent (see the module's note on dense flow).
    """
    B, H, W = check_flow_weights(flow, K, weights)
    if not sigma_px > 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    stride = max(1, math.ceil(math.sqrt(H * W / max_points))) if max_points > 0 else 1
    if ((H + stride - 1) // stride) * ((W + stride - 1) // stride) < 8:
        raise ValueError(f"need at least 8 pixels, got fewer ({H}x{W}, stride {stride})")
    with torch.no_grad():
        Kd = K.detach().double()
        x1, x2, w = strided_correspondences(flow, Kd, weights, stride)
        sigma = sigma_px / (0.5 * (Kd[:, 0, 0] + Kd[:, 1, 1])).abs().clamp_min(1e-12)
        unc = pose_covariance(x1, x2, R.double(), t.double(), w, sigma)
    dt = flow.dtype if flow.is_floating_point() else torch.float32
    return PoseUncertainty(unc.covariance, unc.rotation_sigma_deg.to(dt), unc.translation_sigma_deg.to(dt))
