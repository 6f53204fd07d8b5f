"""RANSAC for the fundamental matrix with vectorised 8-point hypotheses, MSAC scoring and local optimisation."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from baselines.classic.bundle_adjustment import BundleAdjustmentConfig, refine_two_view
from baselines.classic.eight_point import fundamental_from_matches, sampson_error_sq, sampson_gradient_norm_sq
from baselines.classic.essential import essential_from_fundamental_k, pose_from_essential


@dataclass(frozen=True)
class RansacConfig:
    """Options of the fundamental-matrix RANSAC.

    Attributes:
        threshold: inlier threshold on the Sampson distance, pixels.
        confidence: stop when the probability of having drawn an all-inlier sample reaches this.
        max_iterations: hypotheses at most.
        min_iterations: hypotheses at least.
        batch_size: hypotheses solved together per 8-point call.
        lo_iterations: iteratively reweighted 8-point refits (LO-RANSAC) run on every new best hypothesis.
        seed: seed of the sampler, so results are reproducible.
    """

    threshold: float = 3.0
    confidence: float = 0.9999
    max_iterations: int = 20000
    min_iterations: int = 10000
    batch_size: int = 256
    lo_iterations: int = 8
    seed: int = 0


@dataclass(frozen=True)
class RansacResult:
    """Outcome of :func:`fundamental_ransac`.

    Attributes:
        F: ``(3, 3)`` float64 fundamental matrix, ``[x_t, 1]^T F [x_s, 1] = 0``.
        inliers: ``(N,)`` bool mask of the correspondences within the threshold.
        iterations: hypotheses drawn.
        score: MSAC cost (sum of truncated squared Sampson distances) of ``F``.
    """

    F: torch.Tensor
    inliers: torch.Tensor
    iterations: int
    score: float


def _msac_score(err_sq: torch.Tensor, thr_sq: float) -> torch.Tensor:
    return err_sq.clamp(max=thr_sq).sum(dim=-1)


def _local_optimisation(pts_src: torch.Tensor, pts_tgt: torch.Tensor, F: torch.Tensor, thr_sq: float,
                        iterations: int) -> tuple[torch.Tensor, float]:
    """Refit F to its inliers by iteratively reweighted 8-point steps that approximate Sampson minimisation."""
    best_F = F
    best_score = float(_msac_score(sampson_error_sq(pts_src, pts_tgt, F[None]), thr_sq))
    cur = F
    for _ in range(iterations):
        err = sampson_error_sq(pts_src, pts_tgt, cur[None])[0]
        inl = err < thr_sq
        if int(inl.sum()) < 8:
            break
        # Tukey-like robust weight times 1 / (Sampson denominator): the algebraic fit then approximates
        # the Sampson (first-order geometric) error of the inliers.
        robust = (1.0 - err[inl] / thr_sq) ** 2 + 1e-3
        grad = sampson_gradient_norm_sq(pts_src[inl], pts_tgt[inl], cur).clamp(min=1e-12)
        w = robust / grad
        cand = fundamental_from_matches(pts_src[inl][None], pts_tgt[inl][None], (w / w.max())[None])[0]
        if not torch.isfinite(cand).all():
            break
        score = float(_msac_score(sampson_error_sq(pts_src, pts_tgt, cand[None]), thr_sq))
        if score < best_score - 1e-12:
            best_score, best_F = score, cand
            cur = cand
        else:
            break
    return best_F, best_score


def fundamental_from_motion(R: torch.Tensor, t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """``F = K^-T [t]_x R K^-1`` of a calibrated motion ``T_tgt_src`` (shared ``K``)."""
    Kinv = torch.linalg.inv(K)
    tx = torch.zeros(3, 3, dtype=R.dtype)
    tx[0, 1], tx[0, 2], tx[1, 2] = -t[2], t[1], -t[0]
    tx = tx - tx.T
    return Kinv.T @ tx @ R @ Kinv


def calibrated_local_optimisation(pts_src: torch.Tensor, pts_tgt: torch.Tensor, F: torch.Tensor, K: torch.Tensor,
                                  thr_sq: float, rounds: int = 3, ba_iterations: int = 10
                                  ) -> tuple[torch.Tensor, float]:
    """Make F calibrated and refine it: E = K^T F K, cheirality, two-view BA on the inliers, re-select inliers.

    Returns:
        ``(F (3, 3), MSAC score)`` of the best calibrated model found (or the input when nothing improves).
    """
    best_F = F
    best_score = float(_msac_score(sampson_error_sq(pts_src, pts_tgt, F[None]), thr_sq))
    cur = F
    for _ in range(rounds):
        inl = sampson_error_sq(pts_src, pts_tgt, cur[None])[0] < thr_sq
        if int(inl.sum()) < 8:
            break
        R, t, _ = pose_from_essential(essential_from_fundamental_k(cur, K), K, pts_src[inl], pts_tgt[inl])
        ba = refine_two_view(R, t, pts_src[inl], pts_tgt[inl], K, BundleAdjustmentConfig(iterations=ba_iterations))
        cand = fundamental_from_motion(ba.R, ba.t, K)
        if not torch.isfinite(cand).all():
            break
        score = float(_msac_score(sampson_error_sq(pts_src, pts_tgt, cand[None]), thr_sq))
        if score < best_score - 1e-12:
            best_F, best_score, cur = cand, score, cand
        else:
            break
    return best_F, best_score


def fundamental_ransac(pts_src: torch.Tensor, pts_tgt: torch.Tensor, config: RansacConfig | None = None,
                       K: torch.Tensor | None = None) -> RansacResult:
    """Robustly estimate the fundamental matrix of two views from putative matches.

    Minimal samples of 8 correspondences are drawn in batches and solved together by the normalised 8-point
    algorithm; each hypothesis is scored by MSAC on the Sampson distance of all matches; every improvement of
    the best hypothesis is locally optimised by reweighted 8-point refits on its inliers (LO-RANSAC). The number of
    hypotheses adapts to the inlier ratio of the best model. With the intrinsics ``K`` known, the local optimisation
    continues in the calibrated model (:func:`calibrated_local_optimisation`: ``E = K^T F K``, cheirality, two-view
    bundle adjustment, re-selected inliers), so the winner and its inliers obey the 5-dof essential constraint
    rather than only the 7-dof fundamental one.

    Args:
        pts_src: ``(N, 2)`` source pixels, ``N >= 8``.
        pts_tgt: ``(N, 2)`` target pixels.
        config: RANSAC options.
        K: optional ``(3, 3)`` intrinsics shared by both views (calibrated local optimisation).

    Returns:
        The best fundamental matrix, its inlier mask, the iterations used and the score.

    Raises:
        ValueError: fewer than 8 correspondences, or shapes that differ.
    """
    config = config or RansacConfig()
    if pts_src.ndim != 2 or pts_src.shape[-1] != 2 or pts_src.shape != pts_tgt.shape:
        raise ValueError(f"pts_src/pts_tgt: expected two (N, 2) tensors of the same shape, got "
                         f"{tuple(pts_src.shape)} and {tuple(pts_tgt.shape)}")
    n = pts_src.shape[0]
    if n < 8:
        raise ValueError(f"pts_src: need at least 8 correspondences, got {n}")
    pts_src = pts_src.to(torch.float64)
    pts_tgt = pts_tgt.to(torch.float64)
    K = None if K is None else K.to(torch.float64)
    thr_sq = float(config.threshold) ** 2
    gen = torch.Generator().manual_seed(int(config.seed))
    best_F = torch.eye(3, dtype=torch.float64)
    best_score = float("inf")
    needed = float(config.max_iterations)
    drawn = 0
    log_fail = math.log(max(1e-12, 1.0 - config.confidence))
    while drawn < min(max(needed, config.min_iterations), config.max_iterations):
        b = int(min(config.batch_size, config.max_iterations - drawn))
        idx = torch.rand(b, n, generator=gen).topk(8, dim=1).indices
        F = fundamental_from_matches(pts_src[idx], pts_tgt[idx])
        ok = torch.isfinite(F).flatten(1).all(dim=1)
        F = torch.where(ok[:, None, None], F, torch.zeros_like(F))
        scores = _msac_score(sampson_error_sq(pts_src, pts_tgt, F), thr_sq)
        scores = torch.where(ok, scores, torch.full_like(scores, float("inf")))
        drawn += b
        k = int(scores.argmin())
        if float(scores[k]) < best_score:
            F_lo, s_lo = _local_optimisation(pts_src, pts_tgt, F[k], thr_sq, config.lo_iterations)
            if K is not None:
                F_lo, s_lo = calibrated_local_optimisation(pts_src, pts_tgt, F_lo, K, thr_sq)
            if s_lo < best_score:
                best_F, best_score = F_lo, s_lo
            n_in = int((sampson_error_sq(pts_src, pts_tgt, best_F[None])[0] < thr_sq).sum())
            w8 = (n_in / n) ** 8
            if w8 >= 1.0:
                needed = 0.0
            elif w8 > 0.0:
                needed = log_fail / math.log(1.0 - w8)
    inliers = sampson_error_sq(pts_src, pts_tgt, best_F[None])[0] < thr_sq
    return RansacResult(F=best_F, inliers=inliers, iterations=drawn, score=best_score)
