"""Relative pose from correspondences: a differentiable, weighted, normalised 8-point essential solve.

The pipeline (all differentiable with respect to the points and the weights, no SVD):

1. Hartley normalisation of the calibrated points (weighted centroid and mean distance);
2. weighted 8-point: ``e`` = eigenvector of the smallest eigenvalue of ``A^T diag(w) A`` (9x9, float64);
3. iteratively reweighted least squares: the weights are multiplied by a Cauchy weight of each point's Sampson
   distance to the previous (detached) solution, so outliers lose their influence;
4. decomposition without SVD: ``t`` spans the left null space of ``E`` (the largest cross product of two of its
   columns); with ``E = [t]_x R`` and ``|t| = 1`` the two rotation candidates are ``cof(E) -+ [t]_x E`` (the
   "twisted pair"), made exactly orthonormal by Newton's polar iteration; the one of the four ``(R, +-t)``
   solutions that puts the most (weighted) points in front of both cameras wins.

Points are in calibrated (normalised camera) coordinates ``K^-1 [x, 1]``; :func:`pose_from_flow` builds them from a
dense flow and ``K``. The convention is fmgeo's: ``T_tgt_src``, ``X_t = R X_s + t``, ``x_t^T E x_s = 0``.

Example:
    >>> import torch, fmgeo
    >>> R, t = fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, 0.1, 0.0]])), torch.tensor([[1.0, 0.0, 0.0]])
    >>> X = torch.rand(1, 50, 3) * 2 - 1 + torch.tensor([0.0, 0.0, 5.0])
    >>> Y = X @ R.transpose(1, 2) + t[:, None]
    >>> R_est, t_est = fmgeo.pose_from_correspondences(X[..., :2] / X[..., 2:], Y[..., :2] / Y[..., 2:])
    >>> bool(torch.allclose(R_est, R, atol=1e-5)), bool(torch.allclose(t_est, t, atol=1e-5))
    (True, True)
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch

from fmgeo._checks import check_intrinsics
from fmgeo._ops import vector_norm
from fmgeo.camera import pixel_grid

__all__ = ["essential_from_correspondences", "motion_from_essential", "pose_from_correspondences",
           "pose_from_flow", "refine_pose_sampson", "sampson_distance"]

_EPS = 1e-12


def _homog(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product along the last dimension (plain ops, so it also exports to ONNX)."""
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2]
    return torch.stack([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1], dim=-1)


def _cholesky_traceable(A: torch.Tensor) -> list:
    """Lower Cholesky factor of SPD ``(B, n, n)`` matrices as a nested list of ``(B,)`` tensors (plain ops, so it
    exports to ONNX, which has neither a factorisation nor a linear solver)."""
    n = A.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        acc = A[:, j, j]
        for k in range(j):
            acc = acc - L[j][k] * L[j][k]
        L[j][j] = acc.clamp_min(1e-30).sqrt()
        for i in range(j + 1, n):
            acc = A[:, i, j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]
            L[i][j] = acc / L[j][j]
    return L


def _cholesky_solve_traceable(L: list, b: list) -> list:
    """``(L L^T)^-1 b`` by forward and back substitution; ``b`` a list of ``(B,)`` tensors."""
    n = len(L)
    y = []
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc = acc - L[i][k] * y[k]
        y.append(acc / L[i][i])
    z = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - L[k][i] * z[k]
        z[i] = acc / L[i][i]
    return z


def _smallest_eigvec_traceable(M: torch.Tensor, iterations: int = 12) -> torch.Tensor:
    """Eigenvector of the smallest eigenvalue of SPD ``(B, n, n)`` matrices by inverse iteration on an unrolled
    Cholesky factorisation: only elementwise ops, for ONNX export (which has no eigensolver)."""
    n = M.shape[-1]
    L = _cholesky_traceable(M)
    x = [torch.ones_like(M[:, 0, 0]) * (1.0 + 0.1 * i) for i in range(n)]
    for _ in range(iterations):
        v = torch.stack(_cholesky_solve_traceable(L, x), dim=-1)
        v = v / vector_norm(v, -1, keepdim=True).clamp_min(1e-300)
        x = list(v.unbind(-1))
    return torch.stack(x, dim=-1)


def _spd_solve_traceable(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``A^-1 b`` for SPD ``(B, n, n)`` ``A`` and ``(B, n)`` ``b`` (unrolled Cholesky; ONNX-exportable)."""
    return torch.stack(_cholesky_solve_traceable(_cholesky_traceable(A), list(b.unbind(-1))), dim=-1)


def _tangent_basis(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors orthogonal to the unit ``t (B, 3)`` and to each other."""
    ex = torch.zeros_like(t)
    ex[:, 0] = 1.0
    ey = torch.zeros_like(t)
    ey[:, 1] = 1.0
    a = torch.where(t[:, :1].abs() < 0.9, ex, ey)
    b1 = _cross(t, a)
    b1 = b1 / vector_norm(b1, -1, keepdim=True).clamp_min(_EPS)
    return b1, _cross(t, b1)


def refine_pose_sampson(x1: torch.Tensor, x2: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                        weights: Optional[torch.Tensor] = None, steps: int = 5,
                        sigma: float | torch.Tensor = 1e-3) -> Tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton refinement of ``(R, t)`` on the robustly weighted Sampson error (5 degrees of freedom).

    The 8-point solution minimises an algebraic error, which is biased under noise; a few Gauss-Newton steps on the
    Sampson distance (rotation by a left increment ``exp([w]_x)``, the unit translation moved in its tangent
    plane) reduce its error several-fold (docs/networks.md has the measurement). Cauchy weights with the scale of
    the weighted median residual (at least ``sigma``), an analytic Jacobian and a damped 5x5 solve: plain ops,
    differentiable, and exportable to ONNX.

    Args:
        x1: ``(B, N, 2)`` calibrated source points.
        x2: ``(B, N, 2)`` calibrated target points.
        R: ``(B, 3, 3)`` initial rotation.
        t: ``(B, 3)`` initial unit translation.
        weights: ``(B, N)`` confidences (None = all 1).
        steps: Gauss-Newton steps.
        sigma: least robust scale in calibrated units (float or ``(B,)``).

    Returns:
        refined ``R (B, 3, 3)`` and unit ``t (B, 3)`` (float64 inside, the dtype of ``x1`` out).
    """
    _check_points(x1, x2, weights)
    dtype = x1.dtype
    with torch.autocast(device_type=x1.device.type, enabled=False):
        h1, h2 = _homog(x1.double()), _homog(x2.double())
        R, t = R.double(), t.double()
        w = torch.ones_like(h1[..., 0]) if weights is None else weights.double().clamp_min(0.0)
        s2 = (sigma.detach().double().reshape(-1, 1) ** 2 if isinstance(sigma, torch.Tensor)
              else h1.new_full((1, 1), float(sigma) ** 2))
        eye3 = torch.eye(3, dtype=R.dtype, device=R.device)
        for _ in range(steps):
            b1, b2 = _tangent_basis(t)
            tx = _skew(t)
            E = tx @ R
            dEs = [tx @ _skew(eye3[k].expand_as(t)) @ R for k in range(3)] + [_skew(b1) @ R, _skew(b2) @ R]
            Ex1 = h1 @ E.transpose(-2, -1)  # (B, N, 3)
            Etx2 = h2 @ E
            n = (h2 * Ex1).sum(-1)
            D = (Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2).clamp_min(1e-18)
            sD = D.sqrt()
            r = n / sD
            cols = []
            for dE in dEs:
                dEx1 = h1 @ dE.transpose(-2, -1)
                dEtx2 = h2 @ dE
                dn = (h2 * dEx1).sum(-1)
                dD = 2 * (Ex1[..., 0] * dEx1[..., 0] + Ex1[..., 1] * dEx1[..., 1] +
                          Etx2[..., 0] * dEtx2[..., 0] + Etx2[..., 1] * dEtx2[..., 1])
                cols.append(dn / sD - n * dD / (2 * D * sD))
            J = torch.stack(cols, dim=-1)  # (B, N, 5)
            with torch.no_grad():
                scale = torch.maximum(_weighted_median(r * r, w), s2.expand_as(r[:, :1]))
                rob = 1.0 / (1.0 + r * r / scale)
            wr = w * rob
            A = (J * wr[..., None]).transpose(1, 2) @ J
            A = A + (1e-9 + 1e-6 * (A * torch.eye(5, dtype=A.dtype, device=A.device)).sum((-2, -1), keepdim=True)
                     / 5) * torch.eye(5, dtype=A.dtype, device=A.device)
            g = ((J * wr[..., None]) * r[..., None]).sum(1)  # (B, 5)
            if torch.jit.is_tracing():
                d = -_spd_solve_traceable(A, g)
            else:
                d = -torch.linalg.solve(A, g[..., None])[..., 0]
            R = _exp_so3(d[:, :3]) @ R
            t = t + d[:, 3:4] * b1 + d[:, 4:5] * b2
            t = t / vector_norm(t, -1, keepdim=True).clamp_min(_EPS)
    return R.to(dtype), t.to(dtype)


def _exp_so3(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula with a series near 0 (plain ops)."""
    th2 = (w * w).sum(-1, keepdim=True)
    th = th2.clamp_min(1e-24).sqrt()
    small = th2 < 1e-8
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2.clamp_min(1e-24))
    K = _skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + a[..., None] * K + b[..., None] * (K @ K)


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    return torch.stack([z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z],
                       dim=-1).reshape(*v.shape[:-1], 3, 3)


def _check_points(x1: torch.Tensor, x2: torch.Tensor, weights: Optional[torch.Tensor]) -> None:
    for name, x in (("x1", x1), ("x2", x2)):
        if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[-1] != 2 or not x.is_floating_point():
            got = f"{tuple(x.shape)} {x.dtype}" if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name} must be a (B, N, 2) float tensor of calibrated points, got {got}")
    if x1.shape != x2.shape:
        raise ValueError(f"x1 and x2 must have the same shape, got {tuple(x1.shape)} and {tuple(x2.shape)}")
    if x1.shape[1] < 8:
        raise ValueError(f"the 8-point solve needs at least 8 correspondences, got N = {x1.shape[1]}")
    if weights is not None and (not isinstance(weights, torch.Tensor) or tuple(weights.shape) != tuple(x1.shape[:2])):
        got = tuple(weights.shape) if isinstance(weights, torch.Tensor) else type(weights).__name__
        raise ValueError(f"weights must be (B, N) = {tuple(x1.shape[:2])}, got {got}")


def sampson_distance(x1: torch.Tensor, x2: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """Squared Sampson distance of correspondences to an essential (or fundamental) matrix.

    Args:
        x1: ``(B, N, 2)`` source points.
        x2: ``(B, N, 2)`` target points.
        E: ``(B, 3, 3)`` with ``x2^T E x1 = 0``.

    Returns:
        ``(B, N)`` squared distances in the units of the points.
    """
    h1, h2 = _homog(x1), _homog(x2)
    Ex1 = h1 @ E.transpose(-2, -1)
    Etx2 = h2 @ E
    num = (h2 * Ex1).sum(-1) ** 2
    den = Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2
    return num / den.clamp_min(_EPS)


def _weighted_median(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``(B, 1)`` weighted median of ``x (B, N)``."""
    xs, i = x.sort(dim=1)
    ws = w.gather(1, i).cumsum(1)
    k = (ws < 0.5 * ws[:, -1:]).sum(1, keepdim=True).clamp(max=x.shape[1] - 1)
    return xs.gather(1, k)


def _normalizer(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Hartley normalisation ``(B, 3, 3)`` from the weighted centroid and mean distance (differentiable)."""
    ws = w.sum(1, keepdim=True).clamp_min(_EPS)
    c = (x * w[..., None]).sum(1) / ws
    dist = ((x - c[:, None]).pow(2).sum(-1).clamp_min(1e-18).sqrt() * w).sum(1, keepdim=True) / ws
    s = (2.0 ** 0.5) / dist.clamp_min(1e-9)
    z, o = torch.zeros_like(s), torch.ones_like(s)
    return torch.cat([s, z, -s * c[:, :1], z, s, -s * c[:, 1:], z, z, o], dim=1).reshape(-1, 3, 3)


def _eight_point(x1: torch.Tensor, x2: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    T1, T2 = _normalizer(x1, w), _normalizer(x2, w)
    p1 = _homog(x1) @ T1.transpose(-2, -1)
    p2 = _homog(x2) @ T2.transpose(-2, -1)
    A = (p2[..., :, None] * p1[..., None, :]).flatten(-2)  # (B, N, 9): row-major E
    wn = w / w.sum(1, keepdim=True).clamp_min(_EPS)
    M = A.transpose(-2, -1) @ (A * wn[..., None])
    # A tiny, distinct ridge keeps the eigenvalues apart in exactly degenerate cases (finite gradients).
    eye = torch.eye(9, dtype=M.dtype, device=M.device)
    tr = (M * eye).sum((-2, -1))[:, None, None]  # the trace (diagonal() exports badly to ONNX in float64)
    M = M + 1e-10 * tr * torch.diag(torch.linspace(1.0, 2.0, 9, dtype=M.dtype, device=M.device))
    if torch.jit.is_tracing():
        En = _smallest_eigvec_traceable(M + 1e-9 * tr * eye).reshape(-1, 3, 3)
    else:
        _, V = torch.linalg.eigh(M)
        En = V[..., 0].reshape(-1, 3, 3)
    E = T2.transpose(-2, -1) @ En @ T1
    return E / (E.pow(2).sum((-2, -1), keepdim=True) / 2).sqrt().clamp_min(_EPS)


def essential_from_correspondences(x1: torch.Tensor, x2: torch.Tensor, weights: Optional[torch.Tensor] = None,
                                   iterations: int = 3, sigma: float = 1e-2) -> torch.Tensor:
    """Weighted, normalised 8-point essential matrix with IRLS (Cauchy weights on the Sampson distance).

    Args:
        x1: ``(B, N, 2)`` calibrated source points, ``N >= 8``.
        x2: ``(B, N, 2)`` calibrated target points.
        weights: ``(B, N)`` non-negative confidences (None = all 1).
        iterations: solves in all; after the first, each point's weight is multiplied by the Cauchy weight
            ``1 / (1 + d^2 / s)`` of its squared Sampson distance ``d^2`` to the previous solution (detached),
            with ``s`` the larger of the weighted median of ``d^2`` and ``sigma^2``.
        sigma: scale of the robust weight, in calibrated units (about ``pixels / f``): a float or a ``(B,)``
            tensor.

    Returns:
        ``(B, 3, 3)`` essential matrix with ``x2^T E x1 = 0``, scaled so its non-zero singular values are about 1
        (float64 inside; the dtype of ``x1`` out).
    """
    _check_points(x1, x2, weights)
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if isinstance(sigma, torch.Tensor):
        if sigma.numel() not in (1, x1.shape[0]):
            raise ValueError(f"sigma must be a float or a (B,) tensor, got shape {tuple(sigma.shape)}")
    elif not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    dtype = x1.dtype
    with torch.autocast(device_type=x1.device.type, enabled=False):
        a, b = x1.double(), x2.double()
        w = torch.ones_like(a[..., 0]) if weights is None else weights.double().clamp_min(0.0)
        w = w + 1e-6 * w.detach().mean(1, keepdim=True).clamp_min(_EPS)
        E = _eight_point(a, b, w)
        s2 = (sigma.detach().double().reshape(-1, 1) ** 2 if isinstance(sigma, torch.Tensor)
              else a.new_full((1, 1), float(sigma) ** 2))
        for _ in range(iterations - 1):
            with torch.no_grad():  # Cauchy weights; the scale anneals from the median residual down to sigma
                d2 = sampson_distance(a, b, E)
                scale = torch.maximum(_weighted_median(d2, w), s2.expand_as(d2[:, :1]))
                rob = 1.0 / (1.0 + d2 / scale)
            E = _eight_point(a, b, w * rob)
    return E.to(dtype)


def _polar(R: torch.Tensor, steps: int = 6) -> torch.Tensor:
    """Nearest orthonormal matrix by Newton's polar iteration (differentiable, no SVD)."""
    R = R / (R.pow(2).sum((-2, -1), keepdim=True) / 3).sqrt().clamp_min(_EPS)
    for _ in range(steps):
        R = 0.5 * (R + torch.linalg.inv(R).transpose(-2, -1))
    return R


def motion_from_essential(E: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor,
                          weights: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """The one of the four ``(R, t)`` of an essential matrix that puts the most points in front of both cameras.

    Args:
        E: ``(B, 3, 3)`` essential matrix.
        x1: ``(B, N, 2)`` calibrated source points.
        x2: ``(B, N, 2)`` calibrated target points.
        weights: ``(B, N)`` weights of the cheirality vote (None = all 1).

    Returns:
        ``R (B, 3, 3)`` and unit ``t (B, 3)`` of ``T_tgt_src``.
    """
    _check_points(x1, x2, weights)
    if not isinstance(E, torch.Tensor) or E.dim() != 3 or E.shape[-2:] != (3, 3) or E.shape[0] != x1.shape[0]:
        got = tuple(E.shape) if isinstance(E, torch.Tensor) else type(E).__name__
        raise ValueError(f"E must be (B, 3, 3) with B = {x1.shape[0]}, got {got}")
    dtype = x1.dtype
    with torch.autocast(device_type=x1.device.type, enabled=False):
        E = E.double()
        E = E / (E.pow(2).sum((-2, -1), keepdim=True) / 2).sqrt().clamp_min(_EPS)
        c = E.transpose(-2, -1)  # rows = columns of E
        crosses = torch.stack([_cross(c[:, 0], c[:, 1]), _cross(c[:, 1], c[:, 2]),
                               _cross(c[:, 2], c[:, 0])], dim=1)  # (B, 3, 3)
        k = vector_norm(crosses, -1).argmax(dim=1)
        t = crosses.gather(1, k[:, None, None].expand(-1, 1, 3))[:, 0]
        t = t / vector_norm(t, -1, keepdim=True).clamp_min(_EPS)
        cof = torch.stack([_cross(E[:, 1], E[:, 2]), _cross(E[:, 2], E[:, 0]),
                           _cross(E[:, 0], E[:, 1])], dim=1)
        tx_E = _skew(t) @ E
        Ra, Rb = _polar(cof - tx_E), _polar(cof + tx_E)
        Rs = torch.stack([Ra, Ra, Rb, Rb], dim=1)  # (B, 4, 3, 3)
        ts = torch.stack([t, -t, t, -t], dim=1)  # (B, 4, 3)
        with torch.no_grad():
            h1, h2 = _homog(x1.double()), _homog(x2.double())
            w = torch.ones_like(h1[..., 0]) if weights is None else weights.double()
            Rx = torch.einsum("bkij,bnj->bkni", Rs, h1)  # (B, 4, N, 3)
            a = _cross(h2[:, None].expand_as(Rx), Rx)
            bb = _cross(h2[:, None].expand_as(Rx), ts[:, :, None].expand_as(Rx))
            d1 = -(a * bb).sum(-1) / (a * a).sum(-1).clamp_min(_EPS)
            d2 = d1 * Rx[..., 2] + ts[:, :, None, 2]
            score = (((d1 > 0) & (d2 > 0)).double() * w[:, None]).sum(-1)  # (B, 4)
            best = score.argmax(dim=1)
        R = Rs.gather(1, best[:, None, None, None].expand(-1, 1, 3, 3))[:, 0]
        t = ts.gather(1, best[:, None, None].expand(-1, 1, 3))[:, 0]
    return R.to(dtype), t.to(dtype)


def pose_from_correspondences(x1: torch.Tensor, x2: torch.Tensor, weights: Optional[torch.Tensor] = None,
                              iterations: int = 3, sigma: float = 1e-2,
                              refine_steps: int = 0) -> Tuple[torch.Tensor, torch.Tensor]:
    """Relative pose ``T_tgt_src`` from calibrated correspondences (weighted 8-point + IRLS + cheirality).

    Args:
        x1: ``(B, N, 2)`` calibrated source points ``(K^-1 [x, 1])_xy``, ``N >= 8``.
        x2: ``(B, N, 2)`` calibrated target points.
        weights: ``(B, N)`` non-negative confidences (None = all 1).
        iterations: IRLS solves (see :func:`essential_from_correspondences`).
        sigma: robust scale in calibrated units.
        refine_steps: Gauss-Newton steps on the Sampson error after the 8-point (:func:`refine_pose_sampson`).

    Returns:
        ``R (B, 3, 3)`` and unit ``t (B, 3)``. Without translation (pure rotation) ``t`` is undetermined (any unit
        vector) while ``R`` stays finite; the scene must not be planar with all points on one plane.
    """
    E = essential_from_correspondences(x1, x2, weights, iterations, sigma)
    R, t = motion_from_essential(E, x1, x2, weights)
    if refine_steps > 0:
        R, t = refine_pose_sampson(x1, x2, R, t, weights, refine_steps, sigma)
    return R, t


def pose_from_flow(flow: torch.Tensor, K: torch.Tensor, weights: Optional[torch.Tensor] = None,
                   iterations: int = 3, sigma_px: float = 1.0, refine_steps: int = 0,
                   stride: int = 1) -> Tuple[torch.Tensor, torch.Tensor]:
    """Relative pose from a dense flow field and intrinsics (every pixel a correspondence).

    Pixels whose target ``x + w`` falls outside the image get weight 0.

    Args:
        flow: ``(B, 2, H, W)`` source -> target flow in pixels.
        K: ``(B, 3, 3)`` intrinsics of ``(H, W)``.
        weights: ``(B, 1, H, W)`` non-negative confidences (None = all 1).
        iterations: IRLS solves.
        sigma_px: robust scale in pixels (converted with the mean focal length).
        refine_steps: Gauss-Newton steps on the Sampson error after the 8-point.
        stride: use every ``stride``-th pixel in each direction (1 = all): the solve's cost falls with
            ``stride**2`` while a dense flow field keeps far more correspondences than the 5 unknowns need.

    Returns:
        ``R (B, 3, 3)`` and unit ``t (B, 3)`` of ``T_tgt_src``.
    """
    if not isinstance(flow, torch.Tensor) or flow.dim() != 4 or flow.shape[1] != 2:
        got = tuple(flow.shape) if isinstance(flow, torch.Tensor) else type(flow).__name__
        raise ValueError(f"flow must be (B, 2, H, W), got {got}")
    B, _, H, W = flow.shape
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != (B, 3, 3):
        got = tuple(K.shape) if isinstance(K, torch.Tensor) else type(K).__name__
        raise ValueError(f"K must be (B, 3, 3) = ({B}, 3, 3), got {got}")
    check_intrinsics(K, "K")
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    if weights is not None and (not isinstance(weights, torch.Tensor) or tuple(weights.shape) != (B, 1, H, W)):
        got = tuple(weights.shape) if isinstance(weights, torch.Tensor) else type(weights).__name__
        raise ValueError(f"weights must be (B, 1, H, W) = ({B}, 1, {H}, {W}), got {got}")
    with torch.autocast(device_type=flow.device.type, enabled=False):
        flow = flow.float() if flow.dtype in (torch.float16, torch.bfloat16) else flow
        K = K.to(flow.dtype)
        grid = pixel_grid(H, W, device=flow.device, dtype=flow.dtype).expand(B, 2, H, W)
        tgt = grid + flow
        inside = ((tgt[:, 0] >= 0) & (tgt[:, 0] <= W - 1) & (tgt[:, 1] >= 0) & (tgt[:, 1] <= H - 1))
        if stride > 1:
            grid, tgt = grid[..., ::stride, ::stride], tgt[..., ::stride, ::stride]
            inside = inside[..., ::stride, ::stride]
            weights = None if weights is None else weights[..., ::stride, ::stride]
        Kinv = torch.linalg.inv(K)
        x1 = (_homog(grid.flatten(2).transpose(1, 2)) @ Kinv.transpose(-2, -1))[..., :2]
        x2 = (_homog(tgt.flatten(2).transpose(1, 2)) @ Kinv.transpose(-2, -1))[..., :2]
        w = inside.flatten(1).to(flow.dtype)
        if weights is not None:
            w = w * weights.flatten(1).to(flow.dtype)
        sigma = sigma_px / (0.5 * (K[:, 0, 0] + K[:, 1, 1]).abs()).clamp_min(_EPS)  # (B,) calibrated units
        return pose_from_correspondences(x1, x2, w, iterations, sigma, refine_steps)
