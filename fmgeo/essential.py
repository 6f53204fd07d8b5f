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

import contextlib
from typing import TYPE_CHECKING, Any, Literal, Optional, Tuple, Union, overload

import torch

from fmgeo._checks import check_correspondences, check_flow_and_intrinsics
from fmgeo._ops import cross, vector_norm
from fmgeo.camera import pixel_grid

if TYPE_CHECKING:  # for the annotations only: pose_from_flow imports fmgeo.degeneracy when it is asked for
    from fmgeo.degeneracy import TwoViewDegeneracy

__all__ = ["essential_from_correspondences", "motion_from_essential", "pose_from_correspondences",
           "pose_from_flow", "refine_pose_sampson", "sampson_distance"]

_EPS = 1e-12


def _homog_cf(x: torch.Tensor) -> torch.Tensor:
    """Points ``(B, N, 2)`` -> homogeneous, channel-first ``(B, 3, N)``: the solver's internal layout (reductions
    over the 3 coordinates and products with 3x3 matrices run over contiguous rows of N, several times faster on
    CPU than over a trailing dimension of 3)."""
    return torch.cat([x.transpose(1, 2), torch.ones_like(x[:, None, :, 0])], dim=1)


def _cholesky_traceable(A: torch.Tensor) -> torch.Tensor:
    """Lower Cholesky factor ``(B, n, n)`` of SPD ``(B, n, n)`` matrices in plain ops, for ONNX export (which has
    neither a factorisation nor a linear solver): one column per step on the whole batch of the remaining matrix
    (right-looking), the diagonal ``sqrt(max(v, 1e-30))``."""
    n = int(A.shape[-1])
    onehot = (torch.eye(n, dtype=A.dtype, device=A.device) > 0).unbind(0)
    keep = torch.ones(n, n, dtype=A.dtype, device=A.device).tril().unbind(1)  # keep[j]: the rows from j on
    S, cols = A, []
    for j in range(n):
        col = S.select(2, j)
        d = col.narrow(1, j, 1).clamp_min(1e-30).sqrt()
        c = torch.where(onehot[j], d, col / d * keep[j])
        if j < n - 1:
            S = S - c.unsqueeze(-1) * c.unsqueeze(-2)
        cols.append(c)
    return torch.stack(cols, dim=-1)


def _lower_inverse_traceable(L: torch.Tensor) -> torch.Tensor:
    """Inverse of lower-triangular ``(B, n, n)`` matrices in plain ops: ``L = D (I + N)`` with ``N`` strictly lower
    (nilpotent), so ``(I + N)^-1 = I - N (I - N (...))`` in ``n - 1`` products, each making one more row exact
    with forward substitution's sums."""
    n = L.shape[-1]
    eye = torch.eye(n, dtype=L.dtype, device=L.device)
    dinv = 1.0 / (L * eye).sum(-1)
    N = L * dinv.unsqueeze(-1) * torch.ones(n, n, dtype=L.dtype, device=L.device).tril(-1)
    X = eye - N
    for _ in range(n - 2):
        X = eye - N @ X
    return X * dinv.unsqueeze(-2)


def _smallest_eigvec_traceable(M: torch.Tensor, iterations: int = 8, squarings: int = 3) -> torch.Tensor:
    """Eigenvector ``(B, n)`` of the smallest eigenvalue of SPD ``(B, n, n)`` matrices by inverse iteration, in
    plain ops for ONNX export (which has no eigensolver): ``P = M^-1`` is formed once from
    :func:`_cholesky_traceable` and :func:`_lower_inverse_traceable` and squared ``squarings`` times (each time
    divided by its trace), then a step is one ``(n, n)`` product with ``P^(2^squarings)``: the error falls as
    ``(lambda_1 / lambda_2)^(iterations 2^squarings)`` (64 inverse-iteration steps by default, in about as many
    ONNX nodes as 12 plain steps). 12 plain steps had not converged on a real 7-Scenes pair at 70x40 with close
    smallest eigenvalues (the exported pose 1e-2 off the eager one)."""
    n = M.shape[-1]
    eye = torch.eye(n, dtype=M.dtype, device=M.device)
    Y = _lower_inverse_traceable(_cholesky_traceable(M))
    P = Y.transpose(1, 2) @ Y
    for _ in range(squarings):
        P = P / (P * eye).sum((-2, -1), keepdim=True).clamp_min(1e-300)
        P = P @ P
    x = (torch.ones_like(M[:, 0]) + torch.arange(n, dtype=M.dtype, device=M.device) * 0.1).unsqueeze(-1)
    for _ in range(iterations):
        v = P @ x
        x = v / vector_norm(v, -2, keepdim=True).clamp_min(1e-300)
    return x.squeeze(-1)


def _spd_solve_traceable(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``A^-1 b`` for SPD ``(B, n, n)`` ``A`` and ``(B, n)`` ``b`` in plain ops (ONNX-exportable)."""
    Y = _lower_inverse_traceable(_cholesky_traceable(A))
    return (Y.transpose(1, 2) @ (Y @ b.unsqueeze(-1))).squeeze(-1)


def _tangent_basis(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors orthogonal to the unit ``t (B, 3)`` and to each other."""
    ex = torch.zeros_like(t)
    ex[:, 0] = 1.0
    ey = torch.zeros_like(t)
    ey[:, 1] = 1.0
    a = torch.where(t[:, :1].abs() < 0.9, ex, ey)
    b1 = cross(t, a, dim=-1)
    b1 = b1 / vector_norm(b1, -1, keepdim=True).clamp_min(_EPS)
    return b1, cross(t, b1, dim=-1)


def refine_pose_sampson(x1: torch.Tensor, x2: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                        weights: Optional[torch.Tensor] = None, steps: int = 5,
                        sigma: float | torch.Tensor = 1e-3,
                        implicit_grad: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton refinement of ``(R, t)`` on the robustly weighted Sampson error (5 degrees of freedom).

    The 8-point solution minimises an algebraic error, which is biased under noise; a few Gauss-Newton steps on the
    Sampson distance (rotation by a left increment ``exp([w]_x)``, the unit translation moved in its tangent
    plane) reduce its error several-fold (docs/networks.md has the measurement). Cauchy weights with the scale of
    the weighted median residual (at least ``sigma``), an analytic Jacobian and a damped 5x5 solve: plain ops,
    differentiable, and exportable to ONNX.

    The Sampson error is the same for ``t`` and ``-t`` (``E`` and ``-E`` have the same epipolar lines), so the steps
    can end at the reversed translation, with most points behind the cameras; this function does not check it.
    :func:`pose_from_correspondences` with ``refine_steps > 0`` chooses the sign again by the cheirality vote; after
    calling this one directly, :func:`motion_from_essential` of ``[t]_x R`` (with the same points; ``[t]_x`` =
    ``kornia.geometry.epipolar.cross_product_matrix(t)``) does so too.

    Args:
        x1: ``(B, N, 2)`` calibrated source points.
        x2: ``(B, N, 2)`` calibrated target points.
        R: ``(B, 3, 3)`` initial rotation.
        t: ``(B, 3)`` initial unit translation.
        weights: ``(B, N)`` confidences (None = all 1).
        steps: Gauss-Newton steps.
        sigma: least robust scale in calibrated units (float or ``(B,)``).
        implicit_grad: differentiate only the last step, taken from the detached result of the others: at a
            converged solution this is the implicit-function gradient of the optimum (``-A^-1 dg/dinput``, the
            Gauss-Newton Hessian standing in for the true one) and the gradient no longer depends on the initial
            ``R, t``; the backward pass and the recorded graph are one step instead of ``steps``. False
            differentiates through every step (unrolled).

    Returns:
        refined ``R (B, 3, 3)`` and unit ``t (B, 3)`` (float64 inside, the dtype of ``x1`` out).
    """
    check_correspondences(x1, x2, weights, 8, "the 8-point solve needs")
    dtype = x1.dtype
    with torch.autocast(device_type=x1.device.type, enabled=False):
        h1, h2, w = _points_cf(x1, x2, weights)
        R, t = _refine_cf(h1, h2, R.double(), t.double(), w, steps, _robust_s2(sigma, h1), implicit_grad)
    return R.to(dtype), t.to(dtype)


def _robust_s2(sigma: float | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``sigma**2`` as a detached ``(B or 1, 1)`` float64 tensor."""
    if isinstance(sigma, torch.Tensor):
        return sigma.detach().double().reshape(-1, 1) ** 2
    return like.new_full((1, 1), float(sigma) ** 2)


def _refine_cf(h1: torch.Tensor, h2: torch.Tensor, R: torch.Tensor, t: torch.Tensor, w: torch.Tensor, steps: int,
               s2: torch.Tensor, implicit_grad: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
    """:func:`refine_pose_sampson` on homogeneous points ``(B, 3, N)`` (float64, autocast off)."""
    if implicit_grad and steps > 1 and torch.is_grad_enabled():
        with torch.no_grad():
            R, t = _refine_cf(h1, h2, R, t, w, steps - 1, s2)
        R, t, steps = R.detach(), t.detach(), 1
    eye3 = torch.eye(3, dtype=R.dtype, device=R.device)
    eye5 = torch.eye(5, dtype=R.dtype, device=R.device)
    basis = torch.cat([eye3[None], _skew(eye3)], dim=0)  # I and the generators [e_k]_x, (4, 3, 3)
    # x2^T E x1 is linear in E: one (B, 9, N) outer product serves E and its five derivatives at every step.
    phi = (h2[:, :, None] * h1[:, None, :]).flatten(1, 2)
    for _ in range(steps):
        r, J, b1, b2 = _sampson_jacobian(phi, h1, h2, R, t, basis)
        with torch.no_grad():
            scale = torch.maximum(_weighted_median(r * r, w), s2.expand_as(r[:, :1]))
            rob = 1.0 / (1.0 + r * r / scale)
        Jw = J * (w * rob)[:, None]
        A = Jw @ J.transpose(1, 2)
        A = A + (1e-9 + 1e-6 * (A * eye5).sum((-2, -1), keepdim=True) / 5) * eye5
        g = (Jw * r[:, None]).sum(2)  # (B, 5)
        if torch.jit.is_tracing():
            d = -_spd_solve_traceable(A, g)
        else:
            d = -torch.linalg.solve(A, g[..., None])[..., 0]
        R = _exp_so3(d[:, :3]) @ R
        t = t + d[:, 3:4] * b1 + d[:, 4:5] * b2
        t = t / vector_norm(t, -1, keepdim=True).clamp_min(_EPS)
    return R, t


def _sampson_jacobian(phi: torch.Tensor, h1: torch.Tensor, h2: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                      basis: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Signed Sampson residuals ``r (B, N)`` of ``E = [t]_x R`` and their Jacobian ``J (B, 5, N)`` along the 5 dof
    (left rotation increments, then the unit translation moved along ``b1, b2``, its tangent basis, also returned).
    ``phi (B, 9, N)``: the outer products ``x2 x1^T``; ``basis``: ``I`` and the generators ``[e_k]_x``, ``(4, 3, 3)``."""
    B = h1.shape[0]
    b1, b2 = _tangent_basis(t)
    # E = [t]_x R and its derivatives along the 5 dof: [t]_x [e_k]_x R (left rotation increments) and
    # [b_k]_x R (the unit translation moved in its tangent plane); (B, 6, 3, 3)
    Es = torch.cat([_skew(t)[:, None] @ basis, _skew(torch.stack([b1, b2], dim=1))], dim=1) @ R[:, None]
    nk = Es.flatten(2) @ phi  # (B, 6, N): x2^T E_k x1
    u = (Es[:, :, :2, :].reshape(B, 12, 3) @ h1).unflatten(1, (6, 2))  # (E_k x1)_xy, (B, 6, 2, N)
    v = (Es[:, :, :, :2].transpose(-2, -1).reshape(B, 12, 3) @ h2).unflatten(1, (6, 2))  # (E_k^T x2)_xy
    n = nk[:, 0]
    D = ((u[:, 0] ** 2).sum(1) + (v[:, 0] ** 2).sum(1)).clamp_min(1e-18)  # (B, N)
    sD = D.sqrt()
    r = n / sD
    dD = 2 * ((u[:, :1] * u[:, 1:]).sum(2) + (v[:, :1] * v[:, 1:]).sum(2))  # (B, 5, N)
    J = nk[:, 1:] / sD[:, None] - (n / (2 * D * sD))[:, None] * dD  # (B, 5, N)
    return r, J, b1, b2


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


def _points_cf(x1: torch.Tensor, x2: torch.Tensor,
               weights: Optional[torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """float64 homogeneous ``(B, 3, N)`` points and non-negative ``(B, N)`` weights (all 1 when None)."""
    h1, h2 = _homog_cf(x1.double()), _homog_cf(x2.double())
    w = torch.ones_like(h1[:, 0]) if weights is None else weights.double().clamp_min(0.0)
    return h1, h2, w


def _check_solve(x1: torch.Tensor, x2: torch.Tensor, weights: Optional[torch.Tensor], iterations: int,
                 sigma: float | torch.Tensor) -> None:
    check_correspondences(x1, x2, weights, 8, "the 8-point solve needs")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    _check_sigma(sigma, x1.shape[0])


def _check_sigma(sigma: float | torch.Tensor, batch: int) -> None:
    if isinstance(sigma, torch.Tensor):
        if sigma.numel() not in (1, batch):
            raise ValueError(f"sigma must be a float or a (B,) tensor, got shape {tuple(sigma.shape)}")
    elif not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")


def sampson_distance(x1: torch.Tensor, x2: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """Squared Sampson distance of correspondences to an essential (or fundamental) matrix.

    Args:
        x1: ``(B, N, 2)`` source points.
        x2: ``(B, N, 2)`` target points.
        E: ``(B, 3, 3)`` with ``x2^T E x1 = 0``.

    Returns:
        ``(B, N)`` squared distances in the units of the points.
    """
    return _sampson_cf(_homog_cf(x1), _homog_cf(x2), E)


def _sampson_cf(h1: torch.Tensor, h2: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """Squared Sampson distances ``(B, N)`` of homogeneous points ``(B, 3, N)``."""
    Ex1 = E @ h1
    Etx2 = E.transpose(-2, -1) @ h2
    num = (h2 * Ex1).sum(1) ** 2
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return num / den.clamp_min(_EPS)


def _weighted_median(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``(B, 1)`` weighted median of ``x (B, N)``."""
    xs, i = x.sort(dim=1)
    ws = w.gather(1, i).cumsum(1)
    k = (ws < 0.5 * ws[:, -1:]).sum(1, keepdim=True).clamp(max=x.shape[1] - 1)
    return xs.gather(1, k)


def _normalizer(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Hartley normalisation ``(B, 3, 3)`` of points ``x (B, 2, N)`` from the weighted centroid and mean distance
    (differentiable)."""
    ws = w.sum(1, keepdim=True).clamp_min(_EPS)
    c = (x * w[:, None]).sum(2) / ws  # (B, 2)
    dist = ((x - c[..., None]).pow(2).sum(1).clamp_min(1e-18).sqrt() * w).sum(1, keepdim=True) / ws
    s = (2.0 ** 0.5) / dist.clamp_min(1e-9)
    z, o = torch.zeros_like(s), torch.ones_like(s)
    return torch.cat([s, z, -s * c[:, :1], z, s, -s * c[:, 1:], z, z, o], dim=1).reshape(-1, 3, 3)


def _eight_point(h1: torch.Tensor, h2: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted normalised 8-point on homogeneous points ``(B, 3, N)``."""
    T1, T2 = _normalizer(h1[:, :2], w), _normalizer(h2[:, :2], w)
    p1, p2 = T1 @ h1, T2 @ h2
    A = (p2[:, :, None] * p1[:, None, :]).flatten(1, 2)  # (B, 9, N): row-major E
    wn = w / w.sum(1, keepdim=True).clamp_min(_EPS)
    M = (A * wn[:, None]) @ A.transpose(1, 2)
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
    _check_solve(x1, x2, weights, iterations, sigma)
    dtype = x1.dtype
    with torch.autocast(device_type=x1.device.type, enabled=False):
        h1, h2, w = _points_cf(x1, x2, weights)
        E = _essential_cf(h1, h2, w, iterations, _robust_s2(sigma, h1))
    return E.to(dtype)


def _essential_cf(h1: torch.Tensor, h2: torch.Tensor, w: torch.Tensor, iterations: int,
                  s2: torch.Tensor) -> torch.Tensor:
    """:func:`essential_from_correspondences` on homogeneous points ``(B, 3, N)`` (float64, autocast off)."""
    w = w + 1e-6 * w.detach().mean(1, keepdim=True).clamp_min(_EPS)
    E = _eight_point(h1, h2, w)
    for _ in range(iterations - 1):
        with torch.no_grad():  # Cauchy weights; the scale anneals from the median residual down to sigma
            d2 = _sampson_cf(h1, h2, E)
            scale = torch.maximum(_weighted_median(d2, w), s2.expand_as(d2[:, :1]))
            rob = 1.0 / (1.0 + d2 / scale)
        E = _eight_point(h1, h2, w * rob)
    return E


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
    check_correspondences(x1, x2, weights, 8, "the 8-point solve needs")
    if not isinstance(E, torch.Tensor) or E.dim() != 3 or E.shape[-2:] != (3, 3) or E.shape[0] != x1.shape[0]:
        got = tuple(E.shape) if isinstance(E, torch.Tensor) else type(E).__name__
        raise ValueError(f"E must be (B, 3, 3) with B = {x1.shape[0]}, got {got}")
    dtype = x1.dtype
    with torch.autocast(device_type=x1.device.type, enabled=False):
        h1, h2 = _homog_cf(x1.double()), _homog_cf(x2.double())
        w = torch.ones_like(h1[:, 0]) if weights is None else weights.double()
        R, t = _motion_cf(E.double(), h1, h2, w)
    return R.to(dtype), t.to(dtype)


def _motion_cf(E: torch.Tensor, h1: torch.Tensor, h2: torch.Tensor,
               w: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """:func:`motion_from_essential` on homogeneous points ``(B, 3, N)`` (float64, autocast off)."""
    E = E / (E.pow(2).sum((-2, -1), keepdim=True) / 2).sqrt().clamp_min(_EPS)
    c = E.transpose(-2, -1)  # rows = columns of E
    crosses = torch.stack([cross(c[:, 0], c[:, 1], dim=-1), cross(c[:, 1], c[:, 2], dim=-1),
                           cross(c[:, 2], c[:, 0], dim=-1)], dim=1)  # (B, 3, 3)
    k = vector_norm(crosses, -1).argmax(dim=1)
    t = crosses.gather(1, k[:, None, None].expand(-1, 1, 3))[:, 0]
    t = t / vector_norm(t, -1, keepdim=True).clamp_min(_EPS)
    cof = torch.stack([cross(E[:, 1], E[:, 2], dim=-1), cross(E[:, 2], E[:, 0], dim=-1),
                       cross(E[:, 0], E[:, 1], dim=-1)], dim=1)
    tx_E = _skew(t) @ E
    Ra, Rb = _polar(cof - tx_E), _polar(cof + tx_E)
    Rs = torch.stack([Ra, Ra, Rb, Rb], dim=1)  # (B, 4, 3, 3)
    ts = torch.stack([t, -t, t, -t], dim=1)  # (B, 4, 3)
    best = _cheirality_cf(h1, h2, Rs, ts, w).argmax(dim=1)
    R = Rs.gather(1, best[:, None, None, None].expand(-1, 1, 3, 3))[:, 0]
    t = ts.gather(1, best[:, None, None].expand(-1, 1, 3))[:, 0]
    return R, t


def _cheirality_cf(h1: torch.Tensor, h2: torch.Tensor, Rs: torch.Tensor, ts: torch.Tensor,
                   w: torch.Tensor) -> torch.Tensor:
    """The weight of the points in front of both cameras under each candidate pose (the cheirality vote).

    Args: homogeneous points ``h1, h2`` ``(B, 3, N)``, candidates ``Rs (B, K, 3, 3)``, ``ts (B, K, 3)``, weights
    ``w (B, N)`` (float64). Returns ``(B, K)``, without a graph (a choice, not a quantity to differentiate).
    """
    with torch.no_grad():
        Rx = Rs @ h1[:, None]  # (B, K, 3, N)
        q = h2[:, None].expand_as(Rx)
        a = cross(q, Rx, dim=-2)
        bb = cross(q, ts[..., None].expand_as(Rx), dim=-2)
        d1 = -(a * bb).sum(2) / (a * a).sum(2).clamp_min(_EPS)  # (B, K, N) depth in the target
        d2 = d1 * Rx[:, :, 2] + ts[:, :, 2:3]
        return (((d1 > 0) & (d2 > 0)).to(w.dtype) * w[:, None]).sum(-1)


def pose_from_correspondences(x1: torch.Tensor, x2: torch.Tensor, weights: Optional[torch.Tensor] = None,
                              iterations: int = 3, sigma: float | torch.Tensor = 1e-2, refine_steps: int = 0,
                              implicit_grad: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
    """Relative pose ``T_tgt_src`` from calibrated correspondences (weighted 8-point + IRLS + cheirality).

    Args:
        x1: ``(B, N, 2)`` calibrated source points ``(K^-1 [x, 1])_xy``, ``N >= 8``.
        x2: ``(B, N, 2)`` calibrated target points.
        weights: ``(B, N)`` non-negative confidences (None = all 1).
        iterations: IRLS solves (see :func:`essential_from_correspondences`).
        sigma: robust scale in calibrated units.
        refine_steps: Gauss-Newton steps on the Sampson error after the 8-point (:func:`refine_pose_sampson`);
            the sign of ``t``, which the Sampson error does not see, is then chosen again by the cheirality vote.
        implicit_grad: with ``refine_steps > 0``, the gradient is that of the refined optimum (the last step of
            :func:`refine_pose_sampson` with ``implicit_grad=True``): the 8-point, IRLS and cheirality solve that
            starts it run without recording a graph.

    Returns:
        ``R (B, 3, 3)`` and unit ``t (B, 3)``. Without translation (pure rotation) ``t`` is undetermined (any unit
        vector) while ``R`` stays finite; the scene must not be planar with all points on one plane.
    """
    _check_solve(x1, x2, weights, iterations, sigma)
    dtype = x1.dtype
    with torch.autocast(device_type=x1.device.type, enabled=False):
        h1, h2, w = _points_cf(x1, x2, weights)
        R, t = _pose_cf(h1, h2, w, iterations, _robust_s2(sigma, h1), refine_steps, implicit_grad)
    return R.to(dtype), t.to(dtype)


def _pose_cf(h1: torch.Tensor, h2: torch.Tensor, w: torch.Tensor, iterations: int, s2: torch.Tensor,
             refine_steps: int, implicit_grad: bool,
             init: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    implicit = implicit_grad and refine_steps > 0
    if init is not None:  # the Sampson steps from the given pose, then the cheirality choice of its essential
        R, t = _refine_cf(h1, h2, init[0].double(), init[1].double(), w, refine_steps, s2, implicit)
        return _motion_cf(_skew(t) @ R, h1, h2, w)
    with torch.no_grad() if implicit else contextlib.nullcontext():
        R, t = _motion_cf(_essential_cf(h1, h2, w, iterations, s2), h1, h2, w)
    if refine_steps > 0:
        R, t = _refine_cf(h1, h2, R, t, w, refine_steps, s2, implicit)
        t = _orient_cf(h1, h2, R, t, w)
    return R, t


def _orient_cf(h1: torch.Tensor, h2: torch.Tensor, R: torch.Tensor, t: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``t`` or ``-t``, whichever puts more weight in front of both cameras with ``R`` (float64, ``(B, 3, N)``).

    The Sampson error does not see the sign of ``t`` (``E`` and ``-E`` have the same epipolar lines), so Gauss-Newton
    steps from a cheirality-checked start can end with most points behind the cameras; this re-checks it. The sign
    is a constant of the gradient (``R`` and ``|t|``'s derivatives pass unchanged).
    """
    score = _cheirality_cf(h1, h2, torch.stack([R, R], 1), torch.stack([t, -t], 1), w)  # (B, 2)
    sign = torch.where(score[:, 1] > score[:, 0], -1.0, 1.0).to(t.dtype)
    return t * sign[:, None]


@overload
def pose_from_flow(flow: torch.Tensor, K: torch.Tensor, weights: Optional[torch.Tensor] = None,
                   iterations: int = 3, sigma_px: float = 1.0, refine_steps: int = 0, stride: int = 1,
                   implicit_grad: bool = False, return_degeneracy: Literal[False] = False,
                   init: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
                   ) -> Tuple[torch.Tensor, torch.Tensor]: ...


@overload
def pose_from_flow(flow: torch.Tensor, K: torch.Tensor, weights: Optional[torch.Tensor] = None,
                   iterations: int = 3, sigma_px: float = 1.0, refine_steps: int = 0, stride: int = 1,
                   implicit_grad: bool = False, *, return_degeneracy: Literal[True],
                   init: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
                   ) -> Tuple[torch.Tensor, torch.Tensor, TwoViewDegeneracy]: ...


@overload
def pose_from_flow(flow: torch.Tensor, K: torch.Tensor, weights: Optional[torch.Tensor] = None,
                   iterations: int = 3, sigma_px: float = 1.0, refine_steps: int = 0, stride: int = 1,
                   implicit_grad: bool = False, return_degeneracy: bool = False,
                   init: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
                   ) -> Union[Tuple[torch.Tensor, torch.Tensor],
                              Tuple[torch.Tensor, torch.Tensor, TwoViewDegeneracy]]: ...


def pose_from_flow(flow: torch.Tensor, K: torch.Tensor, weights: Optional[torch.Tensor] = None,
                   iterations: int = 3, sigma_px: float = 1.0, refine_steps: int = 0,
                   stride: int = 1, implicit_grad: bool = False, return_degeneracy: bool = False,
                   init: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
                   ) -> Union[Tuple[torch.Tensor, torch.Tensor],
                              Tuple[torch.Tensor, torch.Tensor, TwoViewDegeneracy]]:
    """Relative pose from a dense flow field and intrinsics (every pixel a correspondence).

    Pixels whose target ``x + w`` falls outside the image get weight 0.

    Args:
        flow: ``(B, 2, H, W)`` source -> target flow in pixels.
        K: ``(B, 3, 3)`` intrinsics of ``(H, W)``.
        weights: ``(B, 1, H, W)`` non-negative confidences (None = all 1).
        iterations: IRLS solves.
        sigma_px: robust scale in pixels (converted with the mean focal length).
        refine_steps: Gauss-Newton steps on the Sampson error after the 8-point, then the cheirality choice of
            the sign of ``t`` again.
        stride: use every ``stride``-th pixel in each direction (1 = all): the solve's cost falls with
            ``stride**2`` while a dense flow field keeps far more correspondences than the 5 unknowns need.
        implicit_grad: see :func:`pose_from_correspondences` (only with ``refine_steps > 0``).
        return_degeneracy: also return the model selection of :func:`fmgeo.degeneracy_from_flow` (essential vs
            homography vs pure rotation, noise-adapted thresholds of at least 1 px): whether the flow determines
            this pose at all (not on one plane, nor a pure rotation).
        init: ``(R (B, 3, 3), t (B, 3))``: start the ``refine_steps`` Sampson steps from this pose instead of the
            weighted 8-point + IRLS (``iterations`` is then unused), then take the decomposition of the refined
            essential matrix that puts the most weight in front of both cameras (so ``t`` and ``-t`` starts give
            the same answer). A prior on the motion: e.g. ``R = I``, ``t = (0, 0, -1)`` (forward motion), where the
            8-point's basin is a wrong one (driving, docs/experiments.md). Needs ``refine_steps >= 1``.

    Returns:
        ``R (B, 3, 3)`` and unit ``t (B, 3)`` of ``T_tgt_src``; with ``return_degeneracy``,
        ``(R, t, degeneracy)`` with a :class:`fmgeo.TwoViewDegeneracy` (``degenerate (B,)``, ``kind``).
    """
    B, H, W = check_flow_and_intrinsics(flow, K)
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    if weights is not None and (not isinstance(weights, torch.Tensor) or tuple(weights.shape) != (B, 1, H, W)):
        got = tuple(weights.shape) if isinstance(weights, torch.Tensor) else type(weights).__name__
        raise ValueError(f"weights must be (B, 1, H, W) = ({B}, 1, {H}, {W}), got {got}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if init is not None:
        if refine_steps < 1:
            raise ValueError(f"init needs refine_steps >= 1 (the Sampson steps start from it), got {refine_steps}")
        if (not isinstance(init, (tuple, list)) or len(init) != 2 or not all(isinstance(x, torch.Tensor) for x in init)
                or tuple(init[0].shape) != (B, 3, 3) or tuple(init[1].shape) != (B, 3)):
            described: object = type(init).__name__
            if isinstance(init, (tuple, list)):
                described = [tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__ for x in init]
            raise ValueError(f"init must be (R ({B}, 3, 3), t ({B}, 3)), got {described}")
        if not (torch.isfinite(init[0]).all() and torch.isfinite(init[1]).all()):
            raise ValueError("init holds non-finite values")
        if bool((vector_norm(init[1].detach(), -1) < 1e-9).any()):
            raise ValueError("init's t must be non-zero (a direction of translation)")
    n_points = ((H + stride - 1) // stride) * ((W + stride - 1) // stride)
    if n_points < 8:
        raise ValueError(f"the 8-point solve needs at least 8 correspondences, got N = {n_points} "
                         f"({H}x{W} pixels, stride {stride})")
    full_weights = weights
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
        ones = grid.new_ones(B, 1, grid.shape[-2] * grid.shape[-1])
        x1 = (Kinv @ torch.cat([grid.flatten(2), ones], dim=1))[:, :2]  # (B, 2, N) calibrated
        x2 = (Kinv @ torch.cat([tgt.flatten(2), ones], dim=1))[:, :2]
        w = inside.flatten(1).to(flow.dtype)
        if weights is not None:
            w = w * weights.flatten(1).to(flow.dtype)
        sigma = sigma_px / (0.5 * (K[:, 0, 0] + K[:, 1, 1]).abs()).clamp_min(_EPS)  # (B,) calibrated units
        ones = ones.double()
        h1, h2 = torch.cat([x1.double(), ones], dim=1), torch.cat([x2.double(), ones], dim=1)
        if init is not None:
            t0 = init[1].to(h1.device, torch.float64)
            init = (init[0].to(h1.device, torch.float64), t0 / vector_norm(t0, -1, keepdim=True))
        R, t = _pose_cf(h1, h2, w.double().clamp_min(0.0), iterations, _robust_s2(sigma, h1), refine_steps,
                        implicit_grad, init)
    if return_degeneracy:
        from fmgeo.degeneracy import degeneracy_from_flow

        return R.to(flow.dtype), t.to(flow.dtype), degeneracy_from_flow(flow, K, R, t, full_weights)
    return R.to(flow.dtype), t.to(flow.dtype)
