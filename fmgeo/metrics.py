"""Evaluation metrics: DeMoN's depth metrics and flow end-point error.

Pose errors (:func:`fmgeo.rotation_error_deg`, :func:`fmgeo.translation_error_deg`) live in ``pose.py``.
"""

from __future__ import annotations

import math
from typing import Dict, Optional

import torch

from ._amp import autocast_geometry
from ._ops import vector_norm
from ._checks import check_tensor

__all__ = ["depth_metrics", "flow_epe"]

_REDUCTIONS = ("none", "mean")
_SCALES = ("depth", "inv_depth", "log", "none")


def _as_b1hw(x: torch.Tensor, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor) and x.ndim == 3:
        x = x.unsqueeze(1)
    check_tensor(x, name, ("B", 1, "H", "W"), finite=False)
    return x


def _reduce(values: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return values
    ok = torch.isfinite(values)
    if not bool(ok.any()):
        return values.new_tensor(math.nan)
    return values[ok].mean()


@autocast_geometry
def depth_metrics(pred: torch.Tensor, gt: torch.Tensor, mask: Optional[torch.Tensor] = None,
                  reduction: str = "none", scale: str = "depth") -> Dict[str, torch.Tensor]:
    """DeMoN's depth metrics after optimal scaling of the prediction.

    Protocol: pixels count where ``pred`` and ``gt`` are both finite and > 0 (and ``mask`` is True). The
    prediction is then scaled by the least-squares optimal factor ``s`` per batch element. With
    ``scale="depth"`` (default) ``s = argmin sum (s pred - gt)^2 = sum(pred gt) / sum(pred^2)``: least squares on
    **depth**, which is the default of DeMoN's evaluation code (``compute_depth_scale_factor`` with
    ``depth_scaling='abs'``, applied after converting its inverse depths to depths). ``scale="inv_depth"``
    minimises ``sum (1/(s pred) - 1/gt)^2`` (DeMoN's ``'inv'``), ``scale="log"`` minimises
    ``sum (log(s pred) - log gt)^2`` (DeMoN's ``'log'``), ``scale="none"`` keeps metric predictions.
    Then, with ``d = s pred``:

    - ``l1_inv = mean |1/d - 1/gt|``
    - ``sc_inv = sqrt(mean z^2 - (mean z)^2)``, ``z = log d - log gt`` (independent of ``s``)
    - ``l1_rel = mean |d - gt| / gt``

    Args:
        pred: ``(B, 1, H, W)`` (or ``(B, H, W)``) predicted depth.
        gt: same shape, ground-truth depth (0 or non-finite = invalid).
        mask: optional bool tensor of the same shape; False excludes a pixel.
        reduction: ``"none"`` returns ``(B,)`` tensors (one value per batch element; NaN for an element without
            any valid pixel), ``"mean"`` averages over the elements that have valid pixels (scalar tensors).
        scale: ``"depth"``, ``"inv_depth"``, ``"log"`` or ``"none"`` (see above).

    Returns:
        Dict with ``l1_inv``, ``sc_inv``, ``l1_rel``, ``scale`` (the factor ``s``) and ``n_valid`` (valid
        pixel count; summed for ``"mean"``).
    """
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    if scale not in _SCALES:
        raise ValueError(f"scale must be one of {_SCALES}, got {scale!r}")
    pred = _as_b1hw(pred, "pred")
    gt = _as_b1hw(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must have the same shape")
    m = torch.isfinite(pred) & torch.isfinite(gt) & (pred > 0) & (gt > 0)
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or mask.numel() != pred.numel():
            raise ValueError(f"mask must be a tensor shaped like pred {tuple(pred.shape)}, got "
                             f"{tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__}")
        m = m & mask.reshape(pred.shape).bool()
    B = pred.shape[0]
    m = m.reshape(B, -1)
    one = torch.ones((), dtype=pred.dtype, device=pred.device)
    p = torch.where(m, pred.reshape(B, -1), one)
    g = torch.where(m, gt.reshape(B, -1), one)
    mf = m.to(pred.dtype)
    n = mf.sum(1)
    n_safe = n.clamp_min(1)
    if scale == "depth":
        s = (mf * p * g).sum(1) / (mf * p * p).sum(1).clamp_min(torch.finfo(pred.dtype).tiny)
    elif scale == "inv_depth":
        s = (mf / (p * p)).sum(1) / (mf / (p * g)).sum(1).clamp_min(torch.finfo(pred.dtype).tiny)
    elif scale == "log":
        s = torch.exp((mf * (torch.log(g) - torch.log(p))).sum(1) / n_safe)
    else:
        s = torch.ones_like(n)
    s = torch.where(n > 0, s, torch.ones_like(s))
    d = p * s.unsqueeze(1)
    l1_inv = (mf * (1 / d - 1 / g).abs()).sum(1) / n_safe
    z = torch.log(d) - torch.log(g)
    mz = (mf * z).sum(1) / n_safe
    sc_inv = ((mf * z * z).sum(1) / n_safe - mz * mz).clamp_min(0).sqrt()
    l1_rel = (mf * (d - g).abs() / g).sum(1) / n_safe
    empty = n == 0
    nan = torch.full_like(n, math.nan)
    out = {
        "l1_inv": torch.where(empty, nan, l1_inv),
        "sc_inv": torch.where(empty, nan, sc_inv),
        "l1_rel": torch.where(empty, nan, l1_rel),
        "scale": torch.where(empty, nan, s),
    }
    out = {k: _reduce(v, reduction) for k, v in out.items()}
    out["n_valid"] = n if reduction == "none" else n.sum()
    return out


@autocast_geometry
def flow_epe(pred: torch.Tensor, gt: torch.Tensor, mask: Optional[torch.Tensor] = None,
             reduction: str = "none") -> torch.Tensor:
    """Average end-point error ``mean ||pred - gt||_2`` over valid pixels.

    Args:
        pred: ``(..., 2, H, W)`` predicted flow (e.g. ``(B, 2, H, W)`` or ``(B, N, 2, H, W)``).
        gt: same shape, ground-truth flow.
        mask: optional ``(..., 1, H, W)`` or ``(..., H, W)`` bool/float valid mask (nonzero = valid).
        reduction: ``"none"``: one value per leading index ``(...)`` (NaN where no pixel is valid);
            ``"mean"``: the mean over those with valid pixels (scalar).

    Returns:
        EPE in pixels.
    """
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    check_tensor(pred, "pred", ("...", 2, "H", "W"))
    check_tensor(gt, "gt", ("...", 2, "H", "W"))
    if pred.shape != gt.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must have the same shape")
    err = vector_norm(pred - gt, dim=-3)  # (..., H, W)
    if mask is None:
        m = torch.ones_like(err)
    else:
        if not isinstance(mask, torch.Tensor) or mask.numel() != err.numel():
            raise ValueError(f"mask must have shape (..., 1, H, W) matching pred {tuple(pred.shape)}, got "
                             f"{tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__}")
        m = (mask.reshape(err.shape) != 0).to(err.dtype)
    n = m.sum((-2, -1))
    epe = (err * m).sum((-2, -1)) / n.clamp_min(1)
    epe = torch.where(n > 0, epe, torch.full_like(epe, math.nan))
    return _reduce(epe, reduction)
