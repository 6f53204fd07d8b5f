"""Degenerate two-view geometry: model selection between the essential matrix, a homography and a pure rotation.

The 8-point (essential) solve needs a translation and a scene that is not one plane. When a homography
``x2 ~ H x1`` explains the correspondences about as well as the essential model, the pose it returns is not
determined by them:

- ``"rotation"``: a pure rotation ``x2 ~ R x1`` (a homography with ``H = R``) explains them: the camera turned about
  its centre, or the scene is far away; the translation, and with it the depth, is unobservable.
- ``"planar"``: a general homography explains them but no rotation does: the points lie on one plane (e.g. a
  fronto-parallel wall), where the 8-point system has a three-dimensional null space and any of a family of poses
  fits; the returned pose can be tens of degrees off.

The decision follows COLMAP's two-view geometry (``max_H_inlier_ratio`` = 0.8) and ORB-SLAM's initialisation:
count the (weighted) correspondences each model explains (Sampson distance for the essential model, forward
transfer error for the homography and the rotation) and call the pair degenerate when
``inliers(H) / max(inliers(E), inliers(H)) >= max_ratio``. The inlier thresholds adapt to the correspondence noise,
as GRIC's do: the noise scale is estimated from the best-fitting model's median residual, and each model's threshold
is the 99% quantile of its residual's distribution (chi-square with 1 degree of freedom for the Sampson distance, 2
for the transfer error), at least ``threshold`` and at most 4x it. Without that, a noisy (network) flow favours the
essential model, whose 1-d residual absorbs half the noise, and a pure rotation with 1.5 px of noise reads as 30%
rotation inliers instead of 90%.

Example:
    >>> import torch, fmgeo
    >>> K = torch.tensor([[[128.0, 0.0, 79.5], [0.0, 128.0, 63.5], [0.0, 0.0, 1.0]]])
    >>> R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, 0.05, 0.0]]))
    >>> t = torch.tensor([[1.0, 0.0, 0.0]])
    >>> wall = fmgeo.rigid_flow(torch.full((1, 1, 128, 160), 5.0), K, R, t)  # a fronto-parallel plane
    >>> R_est, t_est, info = fmgeo.pose_from_flow(wall, K, return_degeneracy=True)
    >>> info.kind, bool(info.degenerate)
    (['planar'], True)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import torch

from fmgeo._checks import check_correspondences, check_flow_and_intrinsics
from fmgeo._ops import vector_norm
from fmgeo.camera import pixel_grid
from fmgeo.rotation_only import rotation_from_correspondences, rotation_transfer_error

__all__ = ["TwoViewDegeneracy", "homography_from_correspondences", "homography_transfer_error",
           "two_view_degeneracy", "degeneracy_from_flow", "DEGENERACY_MAX_RATIO"]

DEGENERACY_MAX_RATIO = 0.8  # COLMAP's TwoViewGeometryOptions.max_H_inlier_ratio
MAX_THRESHOLD_FACTOR = 4.0  # the noise-adapted inlier thresholds stay below 4 x threshold (COLMAP: 4 px max error)
MIN_EXPLAINED = 0.1  # below this share of the correspondences fitting any model, the solve failed (not degenerate)
_EPS = 1e-12


@dataclass
class TwoViewDegeneracy:
    """What the model selection found, per batch element.

    Attributes:
        degenerate: ``(B,)`` bool: the pose is not determined by the correspondences (``kind != "none"``).
        kind: ``B`` strings: ``"rotation"`` (translation unobservable), ``"planar"`` (one plane, pose ambiguous)
            or ``"none"``.
        essential_inliers: ``(B,)`` weighted share of the correspondences within the threshold of the essential
            model ``[t]_x R`` of the pose.
        homography_ratio: ``(B,)`` inliers of the best homography / inliers of the essential model.
        rotation_ratio: ``(B,)`` inliers of the best pure rotation / inliers of the essential model.
    """

    degenerate: torch.Tensor
    kind: List[str]
    essential_inliers: torch.Tensor
    homography_ratio: torch.Tensor
    rotation_ratio: torch.Tensor


def _normalizer(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Hartley normalisation ``(B, 3, 3)`` of ``x (B, N, 2)`` (weighted centroid, mean distance sqrt 2)."""
    ws = w.sum(1, keepdim=True).clamp_min(_EPS)
    c = (x * w[..., None]).sum(1) / ws
    dist = (vector_norm(x - c[:, None], -1) * w).sum(1, keepdim=True) / ws
    s = (2.0 ** 0.5) / dist.clamp_min(1e-9)
    z, o = torch.zeros_like(s), torch.ones_like(s)
    return torch.cat([s, z, -s * c[:, :1], z, s, -s * c[:, 1:], z, z, o], dim=1).reshape(-1, 3, 3)


def _dlt(x1: torch.Tensor, x2: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted normalised DLT homography ``(B, 3, 3)``, ``x2 ~ H x1``."""
    T1, T2 = _normalizer(x1, w), _normalizer(x2, w)
    h1 = torch.cat([x1, torch.ones_like(x1[..., :1])], -1) @ T1.transpose(-2, -1)
    h2 = torch.cat([x2, torch.ones_like(x2[..., :1])], -1) @ T2.transpose(-2, -1)
    u, v = h2[..., :1] / h2[..., 2:], h2[..., 1:2] / h2[..., 2:]
    z = torch.zeros_like(h1)
    r1 = torch.cat([-h1, z, u * h1], -1)  # (B, N, 9): rows of the DLT system, H row-major
    r2 = torch.cat([z, -h1, v * h1], -1)
    A = torch.cat([r1, r2], 1)
    ww = torch.cat([w, w], 1)
    M = (A * (ww / ww.sum(1, keepdim=True).clamp_min(_EPS))[..., None]).transpose(1, 2) @ A
    _, V = torch.linalg.eigh(M)
    Hn = V[..., 0].reshape(-1, 3, 3)
    H: torch.Tensor = torch.linalg.inv(T2) @ Hn @ T1  # (torch.linalg is not annotated)
    return H / H.pow(2).sum((-2, -1), keepdim=True).sqrt().clamp_min(_EPS)


def homography_transfer_error(x1: torch.Tensor, x2: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """Forward transfer error ``|x2 - pi(H [x1, 1])|`` of correspondences.

    Args:
        x1: ``(B, N, 2)`` source points; ``x2``: ``(B, N, 2)`` target points (any units, e.g. calibrated).
        H: ``(B, 3, 3)`` homography with ``x2 ~ H x1``.

    Returns:
        ``(B, N)`` distances in the units of the points; points mapped to infinity get 1e6.
    """
    p = torch.cat([x1, torch.ones_like(x1[..., :1])], -1) @ H.to(x1.dtype).transpose(-2, -1)
    z = p[..., 2:]
    ok = z.abs() > 1e-12
    err = vector_norm(p[..., :2] / torch.where(ok, z, torch.ones_like(z)) - x2, -1)
    return torch.where(ok[..., 0] & torch.isfinite(err), err, torch.full_like(err, 1e6))


def homography_from_correspondences(x1: torch.Tensor, x2: torch.Tensor, weights: Optional[torch.Tensor] = None,
                                    iterations: int = 3, sigma: float = 1e-3) -> torch.Tensor:
    """The homography ``x2 ~ H x1`` that best explains correspondences (weighted normalised DLT, IRLS).

    After the first solve each point's weight is multiplied by a Cauchy weight of its transfer error, with the
    scale the weighted median error of the previous solve (at least ``sigma``).

    Args:
        x1: ``(B, N, 2)`` source points, ``N >= 4``; ``x2``: ``(B, N, 2)`` target points.
        weights: optional ``(B, N)`` non-negative confidences.
        iterations: solves in all (>= 1).
        sigma: least robust scale, in the units of the points.

    Returns:
        ``(B, 3, 3)`` float64 homography, Frobenius norm 1.
    """
    check_correspondences(x1, x2, weights, 4)
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    a, b = x1.double(), x2.double()
    w0 = torch.ones(a.shape[:2], dtype=a.dtype, device=a.device) if weights is None else \
        weights.double().clamp_min(0)
    with torch.autocast(device_type=a.device.type, enabled=False):
        H = _dlt(a, b, w0)
        for _ in range(iterations - 1):
            err = homography_transfer_error(a, b, H)
            scale = _weighted_median(err, w0).clamp_min(sigma)
            H = _dlt(a, b, w0 / (1.0 + (err / scale) ** 2))
    return H


def _weighted_median(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    xs, i = x.sort(dim=1)
    ws = w.gather(1, i).cumsum(1)
    k = (ws < 0.5 * ws[:, -1:]).sum(1, keepdim=True).clamp(max=x.shape[1] - 1)
    return xs.gather(1, k)


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    return torch.stack([z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z],
                       dim=-1).reshape(*v.shape[:-1], 3, 3)


def _sampson(x1: torch.Tensor, x2: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """Sampson distance (not squared) ``(B, N)``."""
    h1 = torch.cat([x1, torch.ones_like(x1[..., :1])], -1)
    h2 = torch.cat([x2, torch.ones_like(x2[..., :1])], -1)
    Ex1 = h1 @ E.transpose(-2, -1)
    Etx2 = h2 @ E
    num = (h2 * Ex1).sum(-1).abs()
    den = (Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2).clamp_min(_EPS).sqrt()
    return num / den


def two_view_degeneracy(x1: torch.Tensor, x2: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                        weights: Optional[torch.Tensor] = None, threshold: float | torch.Tensor = 1e-2,
                        max_ratio: float = DEGENERACY_MAX_RATIO) -> TwoViewDegeneracy:
    """Whether a pose solved from correspondences is determined by them (essential vs homography vs rotation).

    Args:
        x1: ``(B, N, 2)`` calibrated source points ``(K^-1 [x, 1])_xy``, ``N >= 8``.
        x2: ``(B, N, 2)`` calibrated target points.
        R: ``(B, 3, 3)``, ``t``: ``(B, 3)`` the solved pose ``T_tgt_src`` (its essential model is scored).
        weights: optional ``(B, N)`` confidences (0 = ignore); every model's inliers are weighted by them.
        threshold: inlier threshold in calibrated units (about ``pixels / f``): a float or ``(B,)``.
        max_ratio: degenerate when ``inliers(model) / inliers(E)`` reaches it (COLMAP's 0.8).

    Returns:
        :class:`TwoViewDegeneracy`. A pair with no essential inliers at all (nothing fits) is ``"none"`` with a
        ratio of 0: that is a failed solve, not a degenerate one.
    """
    check_correspondences(x1, x2, weights, 8)
    B = x1.shape[0]
    for name, x, shape in (("R", R, (B, 3, 3)), ("t", t, (B, 3))):
        if not isinstance(x, torch.Tensor) or tuple(x.shape) != shape:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name} must be {shape}, got {got}")
    if not 0 < max_ratio <= 1:
        raise ValueError(f"max_ratio must be in (0, 1], got {max_ratio}")
    with torch.no_grad(), torch.autocast(device_type=x1.device.type, enabled=False):
        a, b = x1.detach().double(), x2.detach().double()
        w = torch.ones(a.shape[:2], dtype=a.dtype, device=a.device) if weights is None else \
            weights.detach().double().clamp_min(0)
        thr = (threshold.detach().double().reshape(-1, 1) if isinstance(threshold, torch.Tensor)
               else a.new_full((1, 1), float(threshold)))
        Rd, td = R.detach().double(), t.detach().double()
        td = td / vector_norm(td, -1, keepdim=True).clamp_min(_EPS)
        total = w.sum(1).clamp_min(_EPS)
        sigma = float(thr.min()) / 2
        e_err = _sampson(a, b, _skew(td) @ Rd)
        H = homography_from_correspondences(a, b, w, iterations=4, sigma=sigma)
        h_err = homography_transfer_error(a, b, H)
        Rr = rotation_from_correspondences(a, b, w, iterations=4, sigma=sigma)
        r_err = rotation_transfer_error(a, b, Rr)
        # the correspondence noise, from the model that fits best (median |N(0, s)| = 0.674 s for the 1-d Sampson
        # distance, median Rayleigh = 1.177 s for the 2-d transfer error); thresholds at the 99% quantile of each
        # residual's distribution (chi-square with 1 and 2 degrees of freedom), at least ``threshold``
        noise = torch.minimum(_weighted_median(e_err, w) / 0.6745, _weighted_median(h_err, w) / 1.1774)
        # capped at MAX_THRESHOLD_FACTOR x threshold: beyond that the correspondences are not a noisy two-view motion
        thr1 = torch.clamp(torch.maximum(thr, 2.576 * noise), max=MAX_THRESHOLD_FACTOR * thr)
        thr2 = torch.clamp(torch.maximum(thr, 3.035 * noise), max=MAX_THRESHOLD_FACTOR * thr)
        e_in = ((e_err < thr1).double() * w).sum(1)
        h_in = ((h_err < thr2).double() * w).sum(1)
        r_in = ((r_err < thr2).double() * w).sum(1)
        best = torch.maximum(e_in, h_in)
        some = best >= MIN_EXPLAINED * total
        h_ratio = torch.where(some, h_in / best.clamp_min(_EPS), torch.zeros_like(e_in))
        r_ratio = torch.where(some, r_in / best.clamp_min(_EPS), torch.zeros_like(e_in)).clamp(max=1.0)
    kind = ["rotation" if float(r) >= max_ratio else "planar" if float(h) >= max_ratio else "none"
            for r, h in zip(r_ratio, h_ratio)]
    return TwoViewDegeneracy(degenerate=torch.tensor([k != "none" for k in kind], device=x1.device), kind=kind,
                             essential_inliers=(e_in / total).float(), homography_ratio=h_ratio.float(),
                             rotation_ratio=r_ratio.float())


def degeneracy_from_flow(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                         weights: Optional[torch.Tensor] = None, threshold_px: float = 1.0,
                         max_ratio: float = DEGENERACY_MAX_RATIO, max_points: int = 4096) -> TwoViewDegeneracy:
    """:func:`two_view_degeneracy` of a dense flow field (every pixel a correspondence, as ``pose_from_flow``).

    Pixels whose target ``x + w`` leaves the image get weight 0; a regular stride keeps about ``max_points``.

    Args:
        flow: ``(B, 2, H, W)`` source -> target flow in pixels.
        K: ``(B, 3, 3)`` intrinsics of ``(H, W)``.
        R: ``(B, 3, 3)``, ``t``: ``(B, 3)`` the pose solved from the flow (or any pose to test the flow against).
        weights: optional ``(B, 1, H, W)`` confidences.
        threshold_px: inlier threshold in pixels (COLMAP and ORB-SLAM use about 1 px on features; converted with
            the mean focal length).
        max_ratio: see :func:`two_view_degeneracy`.
        max_points: about how many pixels to use (0 = all).

    Returns:
        :class:`TwoViewDegeneracy`.
    """
    B, H, W = check_flow_weights(flow, K, weights)
    if not threshold_px > 0:
        raise ValueError(f"threshold_px must be > 0, got {threshold_px}")
    stride = max(1, int((H * W / max_points) ** 0.5 + 0.999)) if max_points > 0 else 1
    with torch.no_grad():
        Kd = K.detach().double()
        x1, x2, w = strided_correspondences(flow, Kd, weights, stride)
        focal = (0.5 * (Kd[:, 0, 0] + Kd[:, 1, 1])).abs().clamp_min(_EPS)
        if x1.shape[1] < 8:
            raise ValueError(f"need at least 8 pixels, got {x1.shape[1]} ({H}x{W}, stride {stride})")
        return two_view_degeneracy(x1, x2, R, t, w, threshold_px / focal, max_ratio)


def strided_correspondences(flow: torch.Tensor, K: torch.Tensor, weights: Optional[torch.Tensor],
                            stride: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Calibrated float64 correspondences ``x1, x2 (B, N, 2)`` and weights ``(B, N)`` of every ``stride``-th pixel
    of a flow (0 where ``x + w`` leaves the image, times ``weights (B, 1, H, W)`` when given); no graph. For the
    checks of a dense flow (:func:`degeneracy_from_flow`, :func:`fmgeo.pose_uncertainty_from_flow`)."""
    B, _, H, W = flow.shape
    with torch.no_grad():
        f = flow.detach().double()
        grid = pixel_grid(H, W, device=f.device, dtype=f.dtype).expand(B, 2, H, W)
        tgt = grid + f
        inside = (tgt[:, 0] >= 0) & (tgt[:, 0] <= W - 1) & (tgt[:, 1] >= 0) & (tgt[:, 1] <= H - 1)
        w = inside.double()
        if weights is not None:
            w = w * weights[:, 0].detach().double().clamp_min(0)
        grid, tgt, w = grid[..., ::stride, ::stride], tgt[..., ::stride, ::stride], w[..., ::stride, ::stride]
        Kinv = torch.linalg.inv(K.detach().double())
        ones = torch.ones_like(grid[:, :1]).flatten(2)
        x1 = (Kinv @ torch.cat([grid.flatten(2), ones], 1))[:, :2].transpose(1, 2)
        x2 = (Kinv @ torch.cat([tgt.flatten(2), ones], 1))[:, :2].transpose(1, 2)
    return x1, x2, w.flatten(1)


def check_flow_weights(flow: object, K: object, weights: object) -> tuple[int, int, int]:
    """``(B, H, W)`` of a flow ``(B, 2, H, W)`` with its intrinsics and optional ``(B, 1, H, W)`` weights (or
    ``ValueError``)."""
    B, H, W = check_flow_and_intrinsics(flow, K)
    if weights is not None and (not isinstance(weights, torch.Tensor) or tuple(weights.shape) != (B, 1, H, W)):
        got = tuple(weights.shape) if isinstance(weights, torch.Tensor) else type(weights).__name__
        raise ValueError(f"weights must be (B, 1, H, W) = ({B}, 1, {H}, {W}), got {got}")
    return B, H, W
