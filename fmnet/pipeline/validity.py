"""Where the depth is determined: parallax validity of one source's prediction, and the warnings about it.

Depth is marked invalid where the flow and pose to every usable target fail to triangulate
(:func:`fmnet.model.parallax_validity`: parallax below ``MIN_PARALLAX_DEG``, behind a camera, not finite).
"""

from __future__ import annotations

import logging

import torch

from fmgeo import scale_intrinsics
from fmnet.model import MIN_PARALLAX_DEG, parallax_validity
from fmnet.photometric import MIN_OVERLAP, flow_overlap

__all__ = ["source_validity", "image_detail_ratio", "MIN_VALID_FRACTION", "IDENTICAL_MEAN_ABS", "MIN_DETAIL_RATIO",
           "MIN_MATCHED_FEATURES"]

log = logging.getLogger("fmnet.pipeline")

MIN_VALID_FRACTION = 0.05  # below this share of pixels with usable parallax, the depth is flagged as unusable
IDENTICAL_MEAN_ABS = 0.5 / 255  # a target whose mean absolute difference to the source is below this is a copy
# Below this detail ratio (image_detail_ratio) an image carries about as little as an 8x8-16x16 picture upscaled:
# measured at 192x160 and 320x256 (bench/degenerate_inputs.py): real frames of 7-Scenes, TUM, KITTI, Middlebury
# and a rendered room 0.12-0.43; 8x8 / 16x16 thumbnails of the same frames upscaled bilinearly 0.009-0.042.
MIN_DETAIL_RATIO = 0.06
OBSERVABILITY_MAX_SIDE = 1280  # larger images are area-downscaled for the feature-based observability check
# A target whose flow fails the overlap check while at least this many SIFT matches agree on one rigid motion (the
# observability check's RANSAC consensus) overlaps the source: the warning then blames the network's flow instead.
MIN_MATCHED_FEATURES = 30


def image_detail_ratio(image: torch.Tensor, factor: int = 4) -> float:
    """How much of an image's contrast survives below ``1/factor`` of its resolution.

    ``mean |I - up(down(I))| / mean |I - mean(I)|`` on the grey image, with an area downsampling by ``factor`` and
    a bilinear upsampling back: about 0.2-0.6 for photographs, near 0 for an upscaled thumbnail or a blank image.

    Args:
        image: ``(3, H, W)`` RGB in [0, 1].
    """
    g = image.float().mean(0, keepdim=True)[None]
    h, w = g.shape[-2:]
    small = torch.nn.functional.adaptive_avg_pool2d(g, (max(h // factor, 1), max(w // factor, 1)))
    back = torch.nn.functional.interpolate(small, size=(h, w), mode="bilinear", align_corners=False)
    contrast = float((g - g.mean()).abs().mean())
    return float((g - back).abs().mean()) / contrast if contrast > 1e-6 else 0.0


def _observability(source_t: torch.Tensor, targets_t: torch.Tensor, K: torch.Tensor) -> list[dict]:
    """The classic pipeline's pure-rotation model selection on SIFT matches, per target (None fields: cannot tell).

    The source is downscaled and its features detected once for all targets.
    """
    try:
        from baselines.classic import PoseConfig, sift_features, translation_observability
    except ImportError:  # the baselines extra is missing: no independent check
        return [{"observable": None, "rotation_inlier_ratio": None} for _ in range(len(targets_t))]
    H, W = source_t.shape[-2:]
    s = OBSERVABILITY_MAX_SIDE / max(H, W)
    if s < 1.0:  # large photographs: the check at most OBSERVABILITY_MAX_SIDE px wide, K scaled with the pixels
        size = (max(round(H * s), 8), max(round(W * s), 8))
        source_t = torch.nn.functional.interpolate(source_t[None].float(), size=size, mode="area")[0]
        targets_t = torch.nn.functional.interpolate(targets_t.float(), size=size, mode="area")
        K = scale_intrinsics(K.double(), size[1] / W, size[0] / H)
    config = PoseConfig()
    features = sift_features(source_t, config.sift)
    return [translation_observability(source_t, t, K.double(), config, features_src=features) for t in targets_t]


def source_validity(flows: torch.Tensor, K: torch.Tensor, T: torch.Tensor, names: list[str], source: str,
                    source_t: torch.Tensor | None = None, targets_t: torch.Tensor | None = None,
                    originals: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
                    observability: list[dict | None] | None = None) -> tuple[torch.Tensor, dict, list[str]]:
    """Per-pixel validity (network size) and the summary entries and warnings about the parallax.

    A pixel is valid where the flow and pose to at least one usable target triangulate it
    (:func:`fmnet.model.parallax_validity`). A target that is a copy of the source (mean absolute difference below
    half a grey level) is not usable whatever flow the network returns for it: its baseline is zero. Nor is a target
    for which the classic model selection (:func:`baselines.classic.translation_observability`: SIFT matches, one
    pure rotation explaining at least 80% of the RANSAC consensus) finds the translation unobservable, because the
    network's flow of a pure rotation triangulates its own noise. Nor is a target that does not overlap the source:
    fewer than :data:`fmnet.photometric.MIN_OVERLAP` of the source's textured pixels match the target warped by the
    flow (:func:`fmnet.photometric.flow_overlap`, 7x7 NCC): unrelated images, noise or a blank view, for which the
    network still returns a smooth flow that triangulates everywhere. The warnings (a copy, no overlap, an
    unobservable translation, less than 5% of usable pixels, a source with almost no detail) are logged and
    returned.

    Args:
        flows: ``(N, 2, h, w)`` source -> target flows in pixels of the network size.
        K: ``(3, 3)`` intrinsics of those pixels.
        T: ``(N, 4, 4)`` poses ``T_tgt_src``.
        names: the N target names; ``source``: the source's name (for the messages).
        source_t: optional ``(3, h, w)`` source image, ``targets_t``: ``(N, 3, h, w)`` (to detect copies).
        originals: optional ``(source (3, H, W), targets (N, 3, H, W), K (3, 3))`` at the images' own resolution,
            where the feature-based observability check runs (default: ``source_t`` / ``targets_t`` / ``K``).
        observability: optional per-target results of that check already made on the same images (the classic
            pipeline's first half, :attr:`fmnet.pipeline.auto.TargetPose.observability`), reused instead of
            matching the images again; None entries are computed.

    Returns:
        ``(valid (1, h, w) bool, info, warnings)``: ``info`` holds ``valid_fraction_network``, ``usable_parallax``,
        ``min_parallax_deg``, ``median_parallax_deg`` and ``per_target`` (``name``, ``valid_fraction``,
        ``median_parallax_deg``, ``identical_to_source``, ``overlap``, ``overlapping``, ``translation_observable``
        (None: too few matches to tell), ``rotation_inlier_ratio`` each), ``detail_ratio``, ``low_detail``,
        ``min_overlap``, ``overlapping_targets``: the entries of ``summary.json``.
    """
    R, t = T[:, :3, :3], T[:, :3, 3]
    f = flows[None].double()
    n = flows.shape[0]
    usable = torch.ones(n, dtype=torch.bool)
    per_target, warnings, maps = [], [], []
    verdicts: list[dict | None] | None = None
    if source_t is not None and targets_t is not None:
        verdicts = list(observability) if observability is not None else [None] * n
        if len(verdicts) != n:
            raise ValueError(f"observability: expected one entry per target ({n}), got {len(verdicts)}")
        missing = [i for i, v in enumerate(verdicts) if v is None]
        if missing:
            o_src, o_tgt, o_K = originals if originals is not None else (source_t, targets_t, K)
            for i, v in zip(missing, _observability(o_src, o_tgt[missing], o_K)):
                verdicts[i] = v
    overlaps = None
    if source_t is not None and targets_t is not None:
        src = source_t.float()[None].expand(n, *source_t.shape)
        overlaps = flow_overlap(src, targets_t.float(), flows.float())[1].tolist()
    for i, name in enumerate(names):
        v_i, p_i = parallax_validity(f[:, i:i + 1], K[None].double(), R[None, i:i + 1], t[None, i:i + 1])
        maps.append((v_i, p_i))
        frac = float(v_i.float().mean())
        med = float(p_i[v_i].median()) if bool(v_i.any()) else 0.0
        same = (source_t is not None and targets_t is not None
                and float((source_t - targets_t[i]).abs().mean()) < IDENTICAL_MEAN_ABS)
        if same:
            usable[i] = False
            frac = 0.0
            warnings.append(f"{source} -> {name}: the target is a copy of the source (zero baseline): it gives no "
                            "parallax and is left out of the depth's validity")
        obs = {"observable": None} if same or verdicts is None else (verdicts[i] or {"observable": None})
        overlap = None if overlaps is None else float(overlaps[i])
        overlapping = overlap is None or overlap >= MIN_OVERLAP
        if not same and not overlapping:
            usable[i] = False
            frac = 0.0
            matched = obs.get("num_inliers") if obs.get("observable") is not None else None
            if matched is not None and matched >= MIN_MATCHED_FEATURES:
                # the features say the views overlap: what failed is the network's flow
                warnings.append(f"{source} -> {name}: the network's flow does not follow the motion: only "
                                f"{overlap:.0%} of the source's textured pixels match the target warped by the flow "
                                f"(at least {MIN_OVERLAP:.0%} for two views of one scene), though {matched} features "
                                "match between the views in one rigid motion; this target gives no depth from the "
                                "network's flow and is left out of the depth's validity")
            else:
                warnings.append(f"{source} -> {name}: the images do not overlap: only {overlap:.0%} of the source's "
                                f"textured pixels match the target warped by the flow (at least {MIN_OVERLAP:.0%} "
                                "for two views of one scene): unrelated images, noise, a blank view, or a motion the "
                                "network's flow does not follow; this target gives no depth and is left out of the "
                                "depth's validity")
        if obs.get("observable") is False:
            usable[i] = False
            frac = 0.0
            warnings.append(f"{source} -> {name}: translation unobservable: one pure rotation explains "
                            f"{obs['rotation_inlier_ratio']:.0%} of the {obs['num_inliers']} matched features (a "
                            "rotation about the camera centre, no motion, or a scene far away): this target gives no "
                            "depth and is left out of the depth's validity")
        elif bool(usable[i]) and frac < MIN_VALID_FRACTION:
            warnings.append(f"{source} -> {name}: no usable parallax ({frac:.1%} of pixels reach "
                            f"{MIN_PARALLAX_DEG} deg): a copy of the source, a pure rotation or too short a baseline")
        per_target.append({"name": name, "valid_fraction": frac, "median_parallax_deg": med,
                           "identical_to_source": bool(same), "overlap": overlap, "overlapping": bool(overlapping),
                           "translation_observable": obs.get("observable"),
                           "rotation_inlier_ratio": obs.get("rotation_inlier_ratio")})
    valid = torch.zeros_like(maps[0][0])
    parallax = torch.zeros_like(maps[0][1])
    for ok, (v_i, p_i) in zip(usable.tolist(), maps):  # the union over the usable targets
        if ok:
            valid, parallax = valid | v_i, torch.maximum(parallax, torch.where(v_i, p_i, torch.zeros_like(p_i)))
    frac = float(valid.float().mean())
    detail = image_detail_ratio(source_t) if source_t is not None else None
    if detail is not None and detail < MIN_DETAIL_RATIO:
        warnings.append(f"{source}: the image has almost no detail at the network size (detail ratio {detail:.3f} < "
                        f"{MIN_DETAIL_RATIO}: an upscaled thumbnail, heavy blur or a blank view): its flow, pose and "
                        "depth are unreliable")
    if frac < MIN_VALID_FRACTION:
        warnings.append(f"{source}: the motion gives no usable parallax ({frac:.1%} of pixels): its depth is "
                        "marked invalid (0) nearly everywhere; use targets taken from other positions")
    for w in warnings:
        log.warning("%s", w)
    info = {"valid_fraction_network": frac, "usable_parallax": frac >= MIN_VALID_FRACTION,
            "detail_ratio": detail, "low_detail": detail is not None and detail < MIN_DETAIL_RATIO,
            "min_parallax_deg": MIN_PARALLAX_DEG, "min_overlap": MIN_OVERLAP,
            "overlapping_targets": sum(bool(p["overlapping"]) for p in per_target),
            "median_parallax_deg": float(parallax[valid].median()) if bool(valid.any()) else 0.0,
            "per_target": per_target}
    return valid[0], info, warnings
