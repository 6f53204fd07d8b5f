"""Where the depth is determined: parallax validity of one source's prediction, and the warnings about it.

Depth is marked invalid where the flow and pose to every usable target fail to triangulate
(:func:`fmnet.model.parallax_validity`: parallax below ``MIN_PARALLAX_DEG``, behind a camera, not finite).
"""

from __future__ import annotations

import logging

import torch

from fmnet.model import MIN_PARALLAX_DEG, parallax_validity

__all__ = ["source_validity", "MIN_VALID_FRACTION", "IDENTICAL_MEAN_ABS"]

log = logging.getLogger("fmnet.pipeline")

MIN_VALID_FRACTION = 0.05  # below this share of pixels with usable parallax, the depth is flagged as unusable
IDENTICAL_MEAN_ABS = 0.5 / 255  # a target whose mean absolute difference to the source is below this is a copy


def source_validity(flows: torch.Tensor, K: torch.Tensor, T: torch.Tensor, names: list[str], source: str,
                    source_t: torch.Tensor | None = None, targets_t: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, dict, list[str]]:
    """Per-pixel validity (network size) and the summary entries and warnings about the parallax.

    A pixel is valid where the flow and pose to at least one usable target triangulate it
    (:func:`fmnet.model.parallax_validity`). A target that is a copy of the source (mean absolute difference below
    half a grey level) is not usable whatever flow the network returns for it: its baseline is zero. The warnings
    (a copy of the source, a target or a source with less than 5% of usable pixels) are logged and returned.

    Args:
        flows: ``(N, 2, h, w)`` source -> target flows in pixels of the network size.
        K: ``(3, 3)`` intrinsics of those pixels.
        T: ``(N, 4, 4)`` poses ``T_tgt_src``.
        names: the N target names; ``source``: the source's name (for the messages).
        source_t: optional ``(3, h, w)`` source image, ``targets_t``: ``(N, 3, h, w)`` (to detect copies).

    Returns:
        ``(valid (1, h, w) bool, info, warnings)``: ``info`` holds ``valid_fraction_network``, ``usable_parallax``,
        ``min_parallax_deg``, ``median_parallax_deg`` and ``per_target`` (``name``, ``valid_fraction``,
        ``median_parallax_deg``, ``identical_to_source`` each), the entries of ``summary.json``.
    """
    R, t = T[:, :3, :3], T[:, :3, 3]
    f = flows[None].double()
    n = flows.shape[0]
    usable = torch.ones(n, dtype=torch.bool)
    per_target, warnings, maps = [], [], []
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
        elif frac < MIN_VALID_FRACTION:
            warnings.append(f"{source} -> {name}: no usable parallax ({frac:.1%} of pixels reach "
                            f"{MIN_PARALLAX_DEG} deg): a copy of the source, a pure rotation or too short a baseline")
        per_target.append({"name": name, "valid_fraction": frac, "median_parallax_deg": med,
                           "identical_to_source": bool(same)})
    valid = torch.zeros_like(maps[0][0])
    parallax = torch.zeros_like(maps[0][1])
    for ok, (v_i, p_i) in zip(usable.tolist(), maps):  # the union over the usable targets
        if ok:
            valid, parallax = valid | v_i, torch.maximum(parallax, torch.where(v_i, p_i, torch.zeros_like(p_i)))
    frac = float(valid.float().mean())
    if frac < MIN_VALID_FRACTION:
        warnings.append(f"{source}: the motion gives no usable parallax ({frac:.1%} of pixels): its depth is "
                        "marked invalid (0) nearly everywhere; use targets taken from other positions")
    for w in warnings:
        log.warning("%s", w)
    info = {"valid_fraction_network": frac, "usable_parallax": frac >= MIN_VALID_FRACTION,
            "min_parallax_deg": MIN_PARALLAX_DEG,
            "median_parallax_deg": float(parallax[valid].median()) if bool(valid.any()) else 0.0,
            "per_target": per_target}
    return valid[0], info, warnings
