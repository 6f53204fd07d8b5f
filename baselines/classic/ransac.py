"""Robust fundamental / essential estimation: OpenCV's C++ USAC (MAGSAC++) generates and scores the hypotheses,
the normalised 8-point algorithm (kornia) fits the model to the consensus set, refined by local optimisation.

The hypothesis loop (minimal samples, scoring every match, adaptive stopping) is the expensive part of RANSAC and
gains nothing from being differentiable, so it runs in C++: ``cv2.findEssentialMat(USAC_MAGSAC)`` (5-point
hypotheses) when the intrinsics are known, ``cv2.findFundamentalMat(USAC_MAGSAC)`` (7-point) otherwise. The model
the classic baseline reports is then fitted to OpenCV's inliers by the method itself: iteratively reweighted
normalised 8-point refits (kornia's ``find_fundamental``) approximating Sampson minimisation, and, with ``K``, the
calibrated local optimisation (``E = K^T F K``, cheirality, two-view bundle adjustment, re-selected inliers).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

import fmgeo
from baselines.classic.bundle_adjustment import BundleAdjustmentConfig, refine_two_view
from baselines.classic.eight_point import fundamental_from_matches, sampson_error_sq, sampson_gradient_norm_sq
from baselines.classic.essential import essential_from_fundamental_k, pose_from_essential


@dataclass(frozen=True)
class RansacConfig:
    """Options of the robust fundamental-matrix estimate.

    Attributes:
        threshold: inlier threshold on the Sampson distance, pixels (the consensus set of the final model).
        hypothesis_threshold: threshold passed to OpenCV's USAC for its hypothesis scoring, pixels (MAGSAC++
            marginalises over noise scales up to it).
        confidence: stop drawing hypotheses when the probability of having drawn an all-inlier sample reaches this.
        max_iterations: hypotheses at most.
        lo_iterations: iteratively reweighted 8-point refits of the consensus set.
        seed: state of OpenCV's sampler, so results are reproducible.
    """

    threshold: float = 3.0
    hypothesis_threshold: float = 1.0
    confidence: float = 0.9999
    max_iterations: int = 10000
    lo_iterations: int = 8
    seed: int = 0


@dataclass(frozen=True)
class RansacResult:
    """Outcome of :func:`fundamental_ransac`.

    Attributes:
        F: ``(3, 3)`` float64 fundamental matrix, ``[x_t, 1]^T F [x_s, 1] = 0``.
        inliers: ``(N,)`` bool mask of the correspondences within the threshold.
        iterations: 8-point refits of the local optimisation (the USAC hypotheses are OpenCV's).
        score: MSAC cost (sum of truncated squared Sampson distances) of ``F``.
    """

    F: torch.Tensor
    inliers: torch.Tensor
    iterations: int
    score: float


def _msac_score(err_sq: torch.Tensor, thr_sq: float) -> torch.Tensor:
    return err_sq.clamp(max=thr_sq).sum(dim=-1)


def _local_optimisation(pts_src: torch.Tensor, pts_tgt: torch.Tensor, F: torch.Tensor, thr_sq: float,
                        iterations: int) -> tuple[torch.Tensor, float, int]:
    """Refit F to its inliers by iteratively reweighted 8-point steps that approximate Sampson minimisation.

    Returns:
        ``(F, MSAC score, refits run)``.
    """
    best_F = F
    best_score = float(_msac_score(sampson_error_sq(pts_src, pts_tgt, F[None]), thr_sq))
    cur = F
    refits = 0
    for _ in range(iterations):
        refits += 1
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
    return best_F, best_score, refits


def fundamental_from_motion(R: torch.Tensor, t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """``F = K^-T [t]_x R K^-1`` of a calibrated motion ``T_tgt_src`` (shared ``(3, 3)`` K; unbatched
    :func:`fmgeo.fundamental_from_pose`)."""
    dt = R.dtype
    return fmgeo.fundamental_from_pose(K.to(dt)[None], K.to(dt)[None], R[None], t.to(dt)[None])[0]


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


def _usac_inliers(pts_src: np.ndarray, pts_tgt: np.ndarray, K: np.ndarray | None,
                  config: RansacConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """OpenCV's USAC MAGSAC++ consensus set ``(N,)`` bool and its model as a fundamental matrix, or None."""
    params = cv2.UsacParams()
    params.confidence = float(config.confidence)
    params.maxIterations = int(config.max_iterations)
    params.threshold = float(config.hypothesis_threshold)
    params.randomGeneratorState = int(config.seed)
    params.sampler = cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MAGSAC
    params.loMethod = cv2.LOCAL_OPTIM_SIGMA
    params.loIterations = 10
    params.loSampleSize = 50
    if K is not None:
        Kc = np.ascontiguousarray(K, dtype=np.float64)  # USAC silently returns None for non-contiguous K
        dist = np.zeros((1, 5))
        model, mask = cv2.findEssentialMat(pts_src, pts_tgt, Kc, Kc, dist, dist, params=params)
    else:
        model, mask = cv2.findFundamentalMat(pts_src, pts_tgt, params=params)
    if model is None or mask is None or model.shape[0] < 3:
        return None
    model = model[:3]  # a 5-point solve may stack several essential matrices; USAC returns its best first
    F = model if K is None else np.linalg.inv(Kc).T @ model @ np.linalg.inv(Kc)
    return mask.reshape(-1).astype(bool), F


def fundamental_ransac(pts_src: torch.Tensor, pts_tgt: torch.Tensor, config: RansacConfig | None = None,
                       K: torch.Tensor | None = None, calibrated_lo: bool = True) -> RansacResult:
    """Robustly estimate the fundamental matrix of two views from putative matches.

    OpenCV's USAC (MAGSAC++ scoring, uniform sampler, seeded) draws and scores the hypotheses in C++: 5-point
    essential matrices when ``K`` is given, 7-point fundamental matrices otherwise. Its consensus set is then
    fitted by the normalised 8-point algorithm (kornia) and locally optimised by reweighted 8-point refits that
    approximate Sampson minimisation (OpenCV's own model is kept instead when its MSAC score is lower); with ``K``, the local optimisation continues in the calibrated model
    (:func:`calibrated_local_optimisation`: ``E = K^T F K``, cheirality, two-view bundle adjustment, re-selected
    inliers), so the winner and its inliers obey the 5-dof essential constraint. The inliers are the matches
    within ``config.threshold`` (Sampson, pixels) of the final model.

    Args:
        pts_src: ``(N, 2)`` source pixels, ``N >= 8``.
        pts_tgt: ``(N, 2)`` target pixels.
        config: options.
        K: optional ``(3, 3)`` intrinsics shared by both views (calibrated hypotheses and local optimisation).
        calibrated_lo: with ``K``, run :func:`calibrated_local_optimisation` (a caller that refines the motion
            itself, as :func:`~baselines.classic.pose.estimate_two_view` does, skips it).

    Returns:
        The fundamental matrix, its inlier mask, the local-optimisation refits and the MSAC score.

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
    usac = _usac_inliers(pts_src.numpy(), pts_tgt.numpy(), None if K is None else K.numpy(), config)
    if usac is None or int(usac[0].sum()) < 8:
        empty = torch.zeros(n, dtype=torch.bool)
        return RansacResult(F=torch.zeros(3, 3, dtype=torch.float64), inliers=empty, iterations=0,
                            score=float("inf"))
    inl = torch.from_numpy(usac[0])
    F = fundamental_from_matches(pts_src[inl][None], pts_tgt[inl][None])[0]
    if not torch.isfinite(F).all():
        F = torch.zeros(3, 3, dtype=torch.float64)
    F, score, refits = _local_optimisation(pts_src, pts_tgt, F, thr_sq, config.lo_iterations)
    F_usac = torch.from_numpy(np.ascontiguousarray(usac[1], dtype=np.float64))
    if torch.isfinite(F_usac).all():  # keep OpenCV's own model when it scores better than the 8-point refit
        s_usac = float(_msac_score(sampson_error_sq(pts_src, pts_tgt, F_usac[None]), thr_sq))
        if s_usac < score:
            F, score = F_usac, s_usac
    if K is not None and calibrated_lo:
        F, score = calibrated_local_optimisation(pts_src, pts_tgt, F, K, thr_sq)
    inliers = sampson_error_sq(pts_src, pts_tgt, F[None])[0] < thr_sq
    return RansacResult(F=F, inliers=inliers, iterations=refits, score=score)
