"""Classic relative pose: SIFT matches, 8-point RANSAC, essential matrix, cheirality, two-view bundle adjustment."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch

import fmgeo
from baselines.classic._inputs import check_intrinsics_3x3, image_to_gray_tensor
from baselines.classic.bundle_adjustment import (BundleAdjustmentConfig, refine_relative_pose_colmap, refine_two_view,
                                                 reprojection_error)
from baselines.classic.errors import ClassicFailure
from baselines.classic.essential import essential_from_fundamental_k, pose_from_essential
from baselines.classic.features import SiftConfig, SiftFeatures, match_descriptors, sift_features
from baselines.classic.eight_point import sampson_error_sq
from baselines.classic.ransac import RansacConfig, fundamental_from_motion, fundamental_ransac
from baselines.classic.triangulation import triangulate_matches

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PoseConfig:
    """Options of the classic pose estimator.

    Attributes:
        sift: feature detection and matching options.
        ransac: fundamental-matrix RANSAC options.
        bundle_adjustment: two-view bundle adjustment options.
        refine: refine the RANSAC pose (otherwise it is returned as it is).
        pose_refiner: ``"colmap"``: pycolmap's C++ ``refine_relative_pose`` (tangent Sampson error) in the
            re-selection rounds, then one two-view bundle adjustment; ``"ba"``: the bundle adjustment in every round.
        reselect_rounds: after refinement, re-select the inliers among all matches with the refined motion
            (Sampson distance below the RANSAC threshold) and refine again, this many times.
        min_matches: fail with fewer putative matches than this.
        min_inliers: fail with fewer RANSAC inliers than this.
        min_front_ratio: fail when fewer than this fraction of inliers triangulate in front of both cameras.
        rotation_threshold: transfer error (pixels) within which an inlier fits the pure-rotation model.
        max_rotation_inlier_ratio: model selection as in COLMAP's two-view geometry (its ``max_H_inlier_ratio``):
            when at least this fraction of the essential inliers also fits one pure rotation, the translation is
            unobservable and the estimate fails with reason ``"rotation"`` instead of returning a confident unit
            translation. 1.0 or more disables the check. Set from measurement (bench/classic_observability.py,
            docs/results.md): 41 real wide-baseline pairs (30-70 deg) have a rotation-inlier share of at most 0.06
            at 1 px and pure rotations 0.94-1.00, so 0.8 / 1 px refuses no wide pair and every pure rotation.
    """

    sift: SiftConfig = field(default_factory=SiftConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    bundle_adjustment: BundleAdjustmentConfig = field(default_factory=BundleAdjustmentConfig)
    refine: bool = True
    pose_refiner: str = "colmap"
    reselect_rounds: int = 2
    min_matches: int = 30
    min_inliers: int = 20
    min_front_ratio: float = 0.6
    rotation_threshold: float = 1.0
    max_rotation_inlier_ratio: float = 0.8


def rotation_inlier_ratio(pts_src: torch.Tensor, pts_tgt: torch.Tensor, K: torch.Tensor, threshold_px: float
                          ) -> tuple[float, torch.Tensor]:
    """Share of matches explained by the best pure rotation (``x_t ~ K R K^-1 x_s``) within ``threshold_px``.

    Args:
        pts_src: ``(M, 2)`` source pixels.
        pts_tgt: ``(M, 2)`` target pixels.
        K: ``(3, 3)`` intrinsics of both.
        threshold_px: inlier threshold on the transfer error, pixels.

    Returns:
        ``(ratio, R)``: the inlier share and the ``(3, 3)`` float64 rotation (robust weighted Kabsch, fmgeo).
    """
    Kd = K.to(torch.float64)
    Kinv = torch.linalg.inv(Kd)

    def calibrated(p: torch.Tensor) -> torch.Tensor:
        h = torch.cat([p.to(torch.float64), torch.ones(len(p), 1, dtype=torch.float64)], 1) @ Kinv.T
        return h[None, :, :2]

    x1, x2 = calibrated(pts_src), calibrated(pts_tgt)
    R = fmgeo.rotation_from_correspondences(x1, x2)
    err_px = fmgeo.rotation_transfer_error(x1, x2, R)[0] * float(0.5 * (Kd[0, 0] + Kd[1, 1]))
    return float((err_px < threshold_px).double().mean()), R[0]


@dataclass(frozen=True)
class TwoViewGeometry:
    """Everything the classic two-view estimate produces.

    Attributes:
        R: ``(3, 3)`` float64 rotation of ``T_tgt_src``.
        t: ``(3,)`` float64 unit translation of ``T_tgt_src``.
        pts_src: ``(M, 2)`` source pixels of the inlier matches.
        pts_tgt: ``(M, 2)`` target pixels of the inlier matches.
        src_index: ``(M,)`` indices of the inliers' source keypoints in the source features.
        depth: ``(M,)`` z-depth of the inliers in the source frame, in units of ``|t| = 1`` (0 where at infinity).
        info: diagnostics (``num_matches``, ``num_inliers``, ``reproj_error_before``, ``reproj_error_after``, ...).
    """

    R: torch.Tensor
    t: torch.Tensor
    pts_src: torch.Tensor
    pts_tgt: torch.Tensor
    src_index: torch.Tensor
    depth: torch.Tensor
    info: dict


def _consensus(img_src, img_tgt, K, config: PoseConfig, features_src: SiftFeatures | None = None):
    """SIFT matches and the fundamental-matrix RANSAC consensus of two views (the first half of the estimate)."""
    g_src = image_to_gray_tensor(img_src, "img_src")
    g_tgt = image_to_gray_tensor(img_tgt, "img_tgt")
    if g_src.shape != g_tgt.shape:
        raise ValueError(f"img_src/img_tgt: image sizes differ, {tuple(g_src.shape)} vs {tuple(g_tgt.shape)}")
    Kd = check_intrinsics_3x3(K, "K")
    f_src = features_src if features_src is not None else sift_features(g_src, config.sift)
    f_tgt = sift_features(g_tgt, config.sift)
    idx = match_descriptors(f_src.descriptors, f_tgt.descriptors, config.sift.ratio, config.sift.mutual)
    info: dict = {"num_keypoints_src": len(f_src), "num_keypoints_tgt": len(f_tgt), "num_matches": int(len(idx))}
    if len(idx) < max(8, config.min_matches):
        raise ClassicFailure(f"too few matches: {len(idx)} < {max(8, config.min_matches)}", "matches", info)
    p_src = torch.from_numpy(f_src.keypoints[idx[:, 0]])
    p_tgt = torch.from_numpy(f_tgt.keypoints[idx[:, 1]])
    # the refinement below continues in the calibrated model, so the RANSAC's own calibrated LO is skipped
    rs = fundamental_ransac(p_src, p_tgt, config.ransac, K=Kd, calibrated_lo=not config.refine)
    info.update(num_inliers=int(rs.inliers.sum()), ransac_iterations=rs.iterations)
    if info["num_inliers"] < max(8, config.min_inliers) and config.max_rotation_inlier_ratio < 1.0:
        # the fundamental matrix of a pure rotation is degenerate (some OpenCV releases then find no consensus):
        # the rotation model may still explain the matches themselves
        ratio, _ = rotation_inlier_ratio(p_src, p_tgt, Kd, config.rotation_threshold)
        info["rotation_inlier_ratio"] = ratio
        if ratio >= config.max_rotation_inlier_ratio:
            raise ClassicFailure(f"translation unobservable: a pure rotation explains {ratio:.0%} of the "
                                 f"{len(p_src)} matches within {config.rotation_threshold:g} px and no fundamental "
                                 f"matrix has a consensus", "rotation", info)
    if info["num_inliers"] < max(8, config.min_inliers):
        raise ClassicFailure(f"too few inliers: {info['num_inliers']} < {max(8, config.min_inliers)}", "inliers",
                             info)
    return Kd, p_src, p_tgt, idx, rs, info


def translation_observability(img_src: np.ndarray | torch.Tensor, img_tgt: np.ndarray | torch.Tensor,
                              K: np.ndarray | torch.Tensor, config: PoseConfig | None = None,
                              features_src: SiftFeatures | None = None) -> dict:
    """Whether two views observe a translation: the model selection of :func:`estimate_two_view` on its own.

    SIFT matches and the RANSAC consensus, then the share of the consensus that one pure rotation explains within
    ``config.rotation_threshold`` px (:func:`rotation_inlier_ratio`). Independent of any network: ``fmnet.pipeline``
    uses it to flag a pure rotation or a copy whose network flow would otherwise triangulate its own noise.

    ``features_src`` (``sift_features(img_src, config.sift)``) skips the source's detection when one source is
    checked against several targets.

    Returns:
        ``{"observable": True / False / None, "rotation_inlier_ratio", "num_matches", "num_inliers"}``;
        ``observable`` is None when there are too few matches or inliers to tell (the ratio is then None).
    """
    config = config or PoseConfig()
    try:
        Kd, p_src, p_tgt, _, rs, info = _consensus(img_src, img_tgt, K, config, features_src)
    except ClassicFailure as exc:
        if exc.reason == "rotation":
            return {"observable": False, "rotation_inlier_ratio": exc.info["rotation_inlier_ratio"],
                    "num_matches": exc.info["num_matches"], "num_inliers": exc.info["num_matches"]}
        return {"observable": None, "rotation_inlier_ratio": None, "num_matches": exc.info.get("num_matches", 0),
                "num_inliers": exc.info.get("num_inliers", 0)}
    ratio, _ = rotation_inlier_ratio(p_src[rs.inliers], p_tgt[rs.inliers], Kd, config.rotation_threshold)
    return {"observable": ratio < config.max_rotation_inlier_ratio, "rotation_inlier_ratio": ratio,
            "num_matches": info["num_matches"], "num_inliers": info["num_inliers"]}


def estimate_two_view(img_src: np.ndarray | torch.Tensor, img_tgt: np.ndarray | torch.Tensor,
                      K: np.ndarray | torch.Tensor, config: PoseConfig | None = None,
                      features_src: SiftFeatures | None = None) -> TwoViewGeometry:
    """Estimate ``T_tgt_src`` and the inlier structure of two views (see :func:`estimate_pose`).

    Args:
        img_src: ``(H, W, 3)`` uint8 array or ``(3, H, W)`` float tensor in [0, 1].
        img_tgt: the target image, same format and size.
        K: ``(3, 3)`` intrinsics of both images.
        config: estimator options.
        features_src: precomputed source features (reused when one source is matched to several targets).

    Returns:
        The motion, the inlier matches with their depths, and the diagnostics.

    Raises:
        ValueError: bad images or intrinsics.
        ClassicFailure: too few matches or inliers, or no motion consistent with cheirality.
    """
    config = config or PoseConfig()
    Kd, p_src, p_tgt, idx, rs, info = _consensus(img_src, img_tgt, K, config, features_src)
    inl = rs.inliers
    s_in, t_in = p_src[inl], p_tgt[inl]
    if config.max_rotation_inlier_ratio < 1.0:
        ratio, _ = rotation_inlier_ratio(s_in, t_in, Kd, config.rotation_threshold)
        info["rotation_inlier_ratio"] = ratio
        if ratio >= config.max_rotation_inlier_ratio:
            raise ClassicFailure(f"translation unobservable: a pure rotation explains {ratio:.0%} of the "
                                 f"{len(s_in)} inliers within {config.rotation_threshold:g} px (the views have no "
                                 f"usable parallax: a rotation about the camera centre, no motion, or a scene far "
                                 f"away)", "rotation", info)
    E = essential_from_fundamental_k(rs.F, Kd)
    R, t, n_front = pose_from_essential(E, Kd, s_in, t_in)
    info["num_in_front"] = n_front
    if n_front < config.min_front_ratio * len(s_in):
        raise ClassicFailure(f"no motion puts enough inliers in front of both cameras: {n_front} of {len(s_in)}",
                             "cheirality", info)
    if config.refine:
        R_ransac, t_ransac = R, t
        thr_sq = float(config.ransac.threshold) ** 2
        for round_ in range(config.reselect_rounds + 1):
            if config.pose_refiner == "colmap":
                R, t = refine_relative_pose_colmap(R, t, s_in, t_in, Kd)
            else:
                ba = refine_two_view(R, t, s_in, t_in, Kd, config.bundle_adjustment)
                R, t = ba.R, ba.t
            if not (torch.isfinite(R).all() and torch.isfinite(t).all()):
                raise ClassicFailure("pose refinement diverged", "refinement", info)
            if round_ == config.reselect_rounds:
                break
            new_inl = sampson_error_sq(p_src, p_tgt, fundamental_from_motion(R, t, Kd)[None])[0] < thr_sq
            if bool((new_inl == inl).all()) or int(new_inl.sum()) < max(8, config.min_inliers):
                break
            inl = new_inl
            s_in, t_in = p_src[inl], p_tgt[inl]
        error_before = reprojection_error(R_ransac, t_ransac, s_in, t_in, Kd)  # on the final inliers
        ba = refine_two_view(R, t, s_in, t_in, Kd, config.bundle_adjustment)  # structure and final polish
        if not (torch.isfinite(ba.R).all() and torch.isfinite(ba.t).all()):
            raise ClassicFailure("bundle adjustment diverged", "refinement", info)
        R, t = ba.R, ba.t
        info["num_inliers"] = int(inl.sum())
        depth = torch.where(ba.inv_depth > 1e-6, 1.0 / ba.inv_depth, torch.zeros_like(ba.inv_depth))
        info.update(reproj_error_before=error_before, reproj_error_after=ba.error_after,
                    ba_iterations=ba.iterations)
    else:
        X, finite = triangulate_matches(s_in, t_in, Kd, R, t)
        depth = torch.where(finite & (X[:, 2] > 0), X[:, 2], torch.zeros_like(X[:, 2]))
    logger.debug("classic pose: %s", info)
    src_index = torch.from_numpy(idx[:, 0])[inl]
    # plain values out, whatever the refiners tracked for their own gradients (kornia releases differ)
    return TwoViewGeometry(R=R.detach(), t=t.detach(), pts_src=s_in, pts_tgt=t_in, src_index=src_index,
                           depth=depth.detach(), info=info)


def estimate_pose(img_src: np.ndarray | torch.Tensor, img_tgt: np.ndarray | torch.Tensor,
                  K: np.ndarray | torch.Tensor, config: PoseConfig | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Relative pose of two calibrated views by the classic pipeline.

    SIFT keypoints (OpenCV) matched with the ratio test and a mutual check; OpenCV's USAC (MAGSAC++, 5-point
    hypotheses, C++) finds the consensus set, which the normalised 8-point algorithm (kornia) refits with
    Sampson-reweighted local optimisation (OpenCV's model is kept when it scores better); ``E = K^T F K``; the
    decomposition with the most points in front of both cameras; pycolmap's ``refine_relative_pose`` (C++, tangent
    Sampson error) with the inliers re-selected by the refined motion; then one two-view bundle adjustment of the
    inliers' reprojection error for the structure (``config.pose_refiner = "ba"`` runs the bundle adjustment in
    every round instead).

    Args:
        img_src: source image, ``(H, W, 3)`` uint8 array or ``(3, H, W)`` float tensor in [0, 1].
        img_tgt: target image, same size.
        K: ``(3, 3)`` intrinsics of both images, in their pixels.
        config: estimator options.

    Returns:
        ``(R (3, 3), t (3,), info)``: float32 ``T_tgt_src`` (``X_t = R X_s + t``) with ``|t| = 1``, and a dict with
        ``num_matches``, ``num_inliers``, ``reproj_error_before``, ``reproj_error_after`` (mean pixels) and more.

    Raises:
        ValueError: bad images (type, shape, size mismatch, non-finite) or intrinsics.
        ClassicFailure: too few matches or inliers, or no motion consistent with cheirality.
    """
    geo = estimate_two_view(img_src, img_tgt, K, config)
    return geo.R.float(), geo.t.float(), dict(geo.info)
