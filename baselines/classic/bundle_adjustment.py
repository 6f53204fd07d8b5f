"""Two-view bundle adjustment: Levenberg-Marquardt on the reprojection error of matches in both views.

Unknowns: the rotation (axis-angle update on the left, 3 dof), the unit translation (2 dof on the sphere) and one
point per match in inverse-depth form ``X = (a, b, 1) / rho`` in the source frame (3 dof). The camera block is
solved by the Schur complement of the block-diagonal point block, so a step costs O(N). Jacobians come from
closed-form derivatives of the pinhole projection. A Huber loss limits the pull of residual outliers.

:func:`refine_relative_pose_colmap` is the C++ alternative for the motion alone: pycolmap's (Ceres)
``refine_relative_pose``, which minimises the tangent Sampson error over the 5 motion dof without points. The
classic pipeline uses it for the inlier re-selection rounds and this module's bundle adjustment once at the end,
for the structure and the final polish (see docs/performance.md, "Classic pipeline").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from kornia.geometry.epipolar import cross_product_matrix

from fmgeo import axis_angle_to_matrix

from baselines.classic.triangulation import normalized_from_pixels, triangulate_matches


@dataclass(frozen=True)
class BundleAdjustmentConfig:
    """Options of :func:`refine_two_view`.

    Attributes:
        iterations: Levenberg-Marquardt iterations at most.
        huber: Huber threshold on a 2D residual, pixels.
        initial_damping: initial LM damping (relative to the diagonal).
        tolerance: stop when the relative cost decrease of an accepted step is below this.
    """

    iterations: int = 30
    huber: float = 1.0
    initial_damping: float = 1e-3
    tolerance: float = 1e-8


@dataclass(frozen=True)
class BundleAdjustmentResult:
    """Outcome of :func:`refine_two_view`.

    Attributes:
        R: ``(3, 3)`` refined rotation of ``T_tgt_src``.
        t: ``(3,)`` refined unit translation.
        points: ``(N, 3)`` refined points in the source frame (may be very far for rho ~ 0).
        inv_depth: ``(N,)`` refined inverse depths ``rho`` (z-depth = 1 / rho).
        error_before: mean reprojection error (pixels, over both views) at the start, DLT points.
        error_after: mean reprojection error after refinement.
        iterations: LM iterations run.
    """

    R: torch.Tensor
    t: torch.Tensor
    points: torch.Tensor
    inv_depth: torch.Tensor
    error_before: float
    error_after: float
    iterations: int


def _tangent_basis(t: torch.Tensor) -> torch.Tensor:
    """``(3, 2)`` orthonormal basis of the plane orthogonal to unit ``t``."""
    a = torch.zeros(3, dtype=t.dtype)
    a[int(t.abs().argmin())] = 1.0
    b1 = torch.linalg.cross(t, a)
    b1 = b1 / b1.norm()
    b2 = torch.linalg.cross(t, b1)
    return torch.stack([b1, b2], dim=1)


def _residuals_and_jacobians(pts: torch.Tensor, R: torch.Tensor, t: torch.Tensor, B: torch.Tensor, K: torch.Tensor,
                             obs_src: torch.Tensor, obs_tgt: torch.Tensor, jacobians: bool = True):
    """Residuals ``(N, 4)`` (source u, v, target u, v) and their analytic Jacobians.

    The camera update is ``R <- exp([dw]_x) R``, ``t <- normalise(t + B dtau)``; at the linearisation point
    ``dh/ddw = -[R x]_x`` and ``dh/ddtau = rho B`` for ``h = R x + rho t``, ``x = (a, b, 1)``.

    Returns:
        ``(r (N, 4), Jc (N, 4, 5) or None, Jp (N, 4, 3) or None)``.
    """
    n = pts.shape[0]
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    ray = torch.cat([pts[:, :2], torch.ones_like(pts[:, :1])], dim=1)
    r_src = torch.stack([fx * pts[:, 0] + s * pts[:, 1] + cx, fy * pts[:, 1] + cy], dim=1) - obs_src
    Rx = ray @ R.T
    h = Rx + pts[:, 2:3] * t
    z = h[:, 2].clamp(min=1e-9)
    r_tgt = torch.stack([(fx * h[:, 0] + s * h[:, 1]) / z + cx, fy * h[:, 1] / z + cy], dim=1) - obs_tgt
    r = torch.cat([r_src, r_tgt], dim=1)
    if not jacobians:
        return r, None, None
    zero = torch.zeros_like(z)
    dpi = torch.stack([
        torch.stack([fx / z, s / z, -(fx * h[:, 0] + s * h[:, 1]) / z**2], dim=1),
        torch.stack([zero, fy / z, -fy * h[:, 1] / z**2], dim=1),
    ], dim=1)  # (N, 2, 3)
    dh_dw = -cross_product_matrix(Rx)  # (N, 3, 3)
    dh_dtau = pts[:, 2, None, None] * B[None]  # (N, 3, 2)
    dh_dp = torch.stack([R[:, 0].expand(n, 3), R[:, 1].expand(n, 3), t.expand(n, 3)], dim=2)  # (N, 3, 3)
    Jc = torch.zeros(n, 4, 5, dtype=pts.dtype)
    Jc[:, 2:, :3] = dpi @ dh_dw
    Jc[:, 2:, 3:] = dpi @ dh_dtau
    Jp = torch.zeros(n, 4, 3, dtype=pts.dtype)
    Jp[:, 0, 0] = fx
    Jp[:, 0, 1] = s
    Jp[:, 1, 1] = fy
    Jp[:, 2:] = dpi @ dh_dp
    return r, Jc, Jp


def _robust_cost_and_weights(r: torch.Tensor, delta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber cost of each 2D residual pair and IRLS weights ``(N, 4)``."""
    n = torch.stack([r[:, :2].norm(dim=1), r[:, 2:].norm(dim=1)], dim=1)  # (N, 2)
    cost = torch.where(n <= delta, n**2, 2 * delta * n - delta**2)
    w = torch.where(n <= delta, torch.ones_like(n), delta / n.clamp(min=1e-12))
    return cost.sum(), w.repeat_interleave(2, dim=1)


def _mean_error(r: torch.Tensor) -> float:
    return float(torch.cat([r[:, :2].norm(dim=1), r[:, 2:].norm(dim=1)]).mean())


def _initial_points(R: torch.Tensor, t: torch.Tensor, obs_src: torch.Tensor, obs_tgt: torch.Tensor,
                    K: torch.Tensor) -> torch.Tensor:
    """Triangulated (DLT) points in inverse-depth form ``(a, b, rho)`` (``rho = 1e-6`` where not in front)."""
    X, _ = triangulate_matches(obs_src, obs_tgt, K, R, t)
    z = X[:, 2]
    good = z > 1e-6
    ray_obs = normalized_from_pixels(obs_src, K)
    ab = torch.where(good[:, None], X[:, :2] / torch.where(good, z, torch.ones_like(z))[:, None], ray_obs)
    rho = torch.where(good, 1.0 / torch.where(good, z, torch.ones_like(z)), torch.full_like(z, 1e-6))
    return torch.cat([ab, rho[:, None]], dim=1)


def reprojection_error(R: torch.Tensor, t: torch.Tensor, pts_src: torch.Tensor, pts_tgt: torch.Tensor,
                       K: torch.Tensor) -> float:
    """Mean reprojection error (pixels, both views) of the matches triangulated with the motion (what
    :func:`refine_two_view` reports as ``error_before``)."""
    dt = torch.float64
    R, t, K, obs_src, obs_tgt = R.to(dt), t.to(dt), K.to(dt), pts_src.to(dt), pts_tgt.to(dt)
    t = t / t.norm().clamp(min=1e-12)
    pts = _initial_points(R, t, obs_src, obs_tgt, K)
    r, _, _ = _residuals_and_jacobians(pts, R, t, _tangent_basis(t), K, obs_src, obs_tgt, jacobians=False)
    return _mean_error(r)


def refine_two_view(R: torch.Tensor, t: torch.Tensor, pts_src: torch.Tensor, pts_tgt: torch.Tensor,
                    K: torch.Tensor, config: BundleAdjustmentConfig | None = None) -> BundleAdjustmentResult:
    """Refine a two-view motion and its points by minimising the reprojection error in both images.

    Args:
        R: ``(3, 3)`` initial rotation of ``T_tgt_src``.
        t: ``(3,)`` initial translation (normalised internally to unit length).
        pts_src: ``(N, 2)`` inlier source pixels, ``N >= 5``.
        pts_tgt: ``(N, 2)`` inlier target pixels.
        K: ``(3, 3)`` intrinsics shared by both views.
        config: LM options.

    Returns:
        The refined motion (unit ``t``), points, and the mean reprojection errors before and after.

    Raises:
        ValueError: shapes that differ or fewer than 5 matches, non-finite inputs, or a zero translation.
    """
    if pts_src.ndim != 2 or pts_src.shape[-1] != 2 or pts_src.shape != pts_tgt.shape or pts_src.shape[0] < 5:
        raise ValueError(f"pts_src/pts_tgt: expected two (N, 2) tensors of the same shape with N >= 5, got "
                         f"{tuple(pts_src.shape)} and {tuple(pts_tgt.shape)}")
    for name, x in (("R", R), ("t", t), ("pts_src", pts_src), ("pts_tgt", pts_tgt)):
        if not torch.isfinite(x).all():
            raise ValueError(f"{name}: contains non-finite values")
    if float(t.norm()) < 1e-12:
        raise ValueError("t: zero translation; the two-view structure is not observable")
    config = config or BundleAdjustmentConfig()
    dt = torch.float64
    R, t, K = R.to(dt), t.to(dt), K.to(dt)
    obs_src, obs_tgt = pts_src.to(dt), pts_tgt.to(dt)
    t = t / t.norm().clamp(min=1e-12)
    pts = _initial_points(R, t, obs_src, obs_tgt, K)
    B = _tangent_basis(t)
    r, _, _ = _residuals_and_jacobians(pts, R, t, B, K, obs_src, obs_tgt, jacobians=False)
    error_before = _mean_error(r)
    cost, w = _robust_cost_and_weights(r, config.huber)
    lam = config.initial_damping
    it = 0
    for it in range(1, config.iterations + 1):
        B = _tangent_basis(t)
        r, Jc, Jp = _residuals_and_jacobians(pts, R, t, B, K, obs_src, obs_tgt)
        wJc = Jc * w[:, :, None]
        wJp = Jp * w[:, :, None]
        U = torch.einsum("nrc,nrd->cd", wJc, Jc)
        V = torch.einsum("nrc,nrd->ncd", wJp, Jp)
        Wm = torch.einsum("nrc,nrd->ncd", wJc, Jp)  # (N, 5, 3)
        gc = torch.einsum("nrc,nr->c", wJc, r)
        gp = torch.einsum("nrc,nr->nc", wJp, r)
        accepted = False
        for _ in range(10):
            Ua = U + lam * torch.diag(torch.diagonal(U).clamp(min=1e-9))
            Va = V + lam * torch.diag_embed(torch.diagonal(V, dim1=1, dim2=2).clamp(min=1e-9))
            Vinv = torch.linalg.inv(Va)
            WVinv = Wm @ Vinv  # (N, 5, 3)
            S = Ua - torch.einsum("nij,nkj->ik", WVinv, Wm)
            b = -gc + torch.einsum("nij,nj->i", WVinv, gp)
            try:
                dc = torch.linalg.solve(S, b)
            except RuntimeError:
                lam *= 10
                continue
            dp = -torch.einsum("nij,nj->ni", Vinv, gp + torch.einsum("nji,j->ni", Wm, dc))
            R_new = axis_angle_to_matrix(dc[:3]) @ R
            t_new = t + B @ dc[3:]
            t_new = t_new / t_new.norm()
            pts_new = pts + dp
            pts_new[:, 2] = pts_new[:, 2].clamp(min=1e-9)
            r_new, _, _ = _residuals_and_jacobians(pts_new, R_new, t_new, B, K, obs_src, obs_tgt, jacobians=False)
            cost_new, w_new = _robust_cost_and_weights(r_new, config.huber)
            if torch.isfinite(cost_new) and cost_new < cost:
                rel = float((cost - cost_new) / cost.clamp(min=1e-30))
                R, t, pts, r, cost, w = R_new, t_new, pts_new, r_new, cost_new, w_new
                lam = max(lam / 10, 1e-12)
                accepted = True
                break
            lam *= 10
        if not accepted or rel < config.tolerance:
            break
    U_, _, Vh_ = torch.linalg.svd(R)
    R = U_ @ Vh_
    rho = pts[:, 2]
    points = torch.cat([pts[:, :2], torch.ones_like(rho[:, None])], dim=1) / rho[:, None]
    return BundleAdjustmentResult(R=R, t=t, points=points, inv_depth=rho, error_before=error_before,
                                  error_after=_mean_error(r), iterations=it)


def refine_relative_pose_colmap(R: torch.Tensor, t: torch.Tensor, pts_src: torch.Tensor, pts_tgt: torch.Tensor,
                                K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Refine a two-view motion by pycolmap's ``refine_relative_pose`` (Ceres, tangent Sampson error, no points).

    Args:
        R: ``(3, 3)`` rotation of ``T_tgt_src``.
        t: ``(3,)`` translation (any norm).
        pts_src: ``(N, 2)`` inlier source pixels (fmd's integer pixel centres).
        pts_tgt: ``(N, 2)`` inlier target pixels.
        K: ``(3, 3)`` shared intrinsics, zero skew (Ceres' defaults: at most 50 iterations).

    Returns:
        ``(R (3, 3), t (3,))`` float64, unit ``t``; the input motion when pycolmap returns nothing.
    """
    import pycolmap

    Kd = K.detach().to(torch.float64).cpu().numpy()
    # COLMAP puts pixel centres at half-integers: the principal point and the observations both move by 0.5
    cam = pycolmap.Camera(model="PINHOLE", width=int(2 * Kd[0, 2] + 2), height=int(2 * Kd[1, 2] + 2),
                          params=[Kd[0, 0], Kd[1, 1], Kd[0, 2] + 0.5, Kd[1, 2] + 0.5])
    R64 = R.detach().to(torch.float64).cpu()
    U, _, Vh = torch.linalg.svd(R64)
    T0 = pycolmap.Rigid3d(pycolmap.Rotation3d(np.ascontiguousarray((U @ Vh).numpy())),
                          t.detach().to(torch.float64).cpu().numpy())
    ps = np.ascontiguousarray(pts_src.detach().to(torch.float64).cpu().numpy() + 0.5)
    pt = np.ascontiguousarray(pts_tgt.detach().to(torch.float64).cpu().numpy() + 0.5)
    out = pycolmap.refine_relative_pose(T0, cam, ps, cam, pt, np.ones((len(ps), 1), bool))
    if not out:
        return R64, t.detach().to(torch.float64).cpu() / t.norm().clamp(min=1e-12)
    T = out["cam2_from_cam1"]
    R_new = torch.from_numpy(np.asarray(T.rotation.matrix(), dtype=np.float64))
    t_new = torch.from_numpy(np.asarray(T.translation, dtype=np.float64).reshape(3))
    return R_new, t_new / t_new.norm().clamp(min=1e-12)
