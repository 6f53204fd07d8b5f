"""Training losses of the paper: multi-level flow, motion, scale-invariant berHu depth, depth gradients; and the
self-supervised photometric (SSIM + L1) and edge-aware smoothness losses of monodepth2.

All losses return scalar tensors (means over valid pixels / elements; see each function), accept any leading
batch dims where natural (e.g. ``(B, N, 2, h, w)`` flows), and resample full-resolution ground truth to the
prediction's resolution internally.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union, cast

import torch
import torch.nn.functional as nnf

from ._amp import autocast_geometry
from ._ops import vector_norm
from ._checks import check_tensor

__all__ = [
    "flow_loss",
    "motion_loss",
    "scale_invariant_depth_loss",
    "depth_gradient_loss",
    "berhu",
    "resample_flow",
    "resample_depth",
    "ssim",
    "warp_by_flow",
    "photometric_error",
    "photometric_loss",
    "edge_aware_smoothness_loss",
]

Tensors = Union[torch.Tensor, Sequence[torch.Tensor]]


def _valid_like(valid: Optional[torch.Tensor], ref: torch.Tensor, name: str) -> torch.Tensor:
    """Valid mask ``(L, 1, H, W)`` float for a reference ``(L, C, H, W)``."""
    if valid is None:
        return torch.ones_like(ref[:, :1])
    if not isinstance(valid, torch.Tensor) or valid.numel() != ref[:, :1].numel():
        raise ValueError(f"{name} must have shape (..., 1, H, W) matching {tuple(ref.shape)}, got "
                         f"{tuple(valid.shape) if isinstance(valid, torch.Tensor) else type(valid).__name__}")
    v = valid.reshape(ref[:, :1].shape)
    if not bool(torch.isfinite(v.float()).all()):
        raise ValueError(f"{name} contains non-finite values")
    return (v != 0).to(ref.dtype)


@autocast_geometry
def resample_flow(flow: torch.Tensor, valid: Optional[torch.Tensor], size: Tuple[int, int]
                  ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Resample a flow field to ``size = (h, w)``, in the new resolution's pixels.

    Masked area averaging: each output pixel is the mean of the valid input flow it covers, and the vectors are
    divided by the scale ``(W / w, H / h)``. An output pixel is valid if it covers any valid input pixel.

    Args:
        flow: ``(L, 2, H, W)`` flow.
        valid: ``(L, 1, H, W)`` mask or None (all valid).
        size: ``(h, w)``.

    Returns:
        ``flow (L, 2, h, w)`` and ``valid (L, 1, h, w)`` (float 0/1).
    """
    H, W = flow.shape[-2:]
    h, w = size
    v = _valid_like(valid, flow, "valid")
    if (h, w) == (H, W):
        return flow * v, v
    num = nnf.adaptive_avg_pool2d(flow * v, (h, w))
    den = nnf.adaptive_avg_pool2d(v, (h, w))
    ok = den > 0
    out = num / torch.where(ok, den, torch.ones_like(den))
    scale = torch.tensor([w / W, h / H], dtype=flow.dtype, device=flow.device).view(1, 2, 1, 1)
    return out * scale * ok, ok.to(flow.dtype)


@autocast_geometry
def resample_depth(depth: torch.Tensor, valid: Optional[torch.Tensor], size: Tuple[int, int]
                   ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Log depth of a depth map at ``size = (h, w)`` by masked area averaging of ``log depth``.

    Args:
        depth: ``(L, 1, H, W)`` depth; pixels not finite or ``<= 0`` are invalid.
        valid: optional ``(L, 1, H, W)`` mask.
        size: ``(h, w)``.

    Returns:
        ``log_depth (L, 1, h, w)`` (0 where invalid) and ``valid (L, 1, h, w)`` float 0/1.
    """
    v = _valid_like(valid, depth, "mask") * (torch.isfinite(depth) & (depth > 0)).to(depth.dtype)
    logd = torch.log(torch.where(v > 0, depth, torch.ones_like(depth)))
    if tuple(depth.shape[-2:]) == tuple(size):
        return logd * v, v
    num = nnf.adaptive_avg_pool2d(logd * v, size)
    den = nnf.adaptive_avg_pool2d(v, size)
    ok = den > 0
    return num / torch.where(ok, den, torch.ones_like(den)) * ok, ok.to(depth.dtype)


def _as_list(x: Tensors, name: str) -> list[torch.Tensor]:
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, (list, tuple)) and len(x) > 0:
        return list(x)
    raise ValueError(f"{name} must be a tensor or a non-empty list of tensors, got {type(x).__name__}")


@autocast_geometry
def flow_loss(pred_flows: Tensors, gt_flow: Tensors, valid: Optional[torch.Tensor] = None,
              weights: Optional[Sequence[float]] = None) -> torch.Tensor:
    """Multi-level L2 flow loss ``sum_l weight_l mean_x ||w^l - w_gt^l||_2`` (the paper's, per-pixel mean).

    Args:
        pred_flows: a ``(..., 2, h_l, w_l)`` tensor or a list of them (any order of levels), each in its level's
            pixels.
        gt_flow: full-resolution ``(..., 2, H, W)`` flow (resampled to each level by :func:`resample_flow`,
            i.e. masked area averaging and division by the level scale), or a list of per-level ground truths
            aligned with ``pred_flows``.
        valid: optional ``(..., 1, H, W)`` mask of the full-resolution ground truth (ignored for per-level
            ground truth unless it matches each level's size).
        weights: per-level weights (default all 1.0).

    Returns:
        Scalar loss (0 contribution from a level without valid pixels).
    """
    preds = _as_list(pred_flows, "pred_flows")
    gts = gt_flow if isinstance(gt_flow, (list, tuple)) else None
    if gts is not None and len(gts) != len(preds):
        raise ValueError(f"gt_flow has {len(gts)} levels but pred_flows has {len(preds)}")
    if weights is None:
        weights = [1.0] * len(preds)
    if len(weights) != len(preds):
        raise ValueError(f"weights has {len(weights)} entries but pred_flows has {len(preds)}")
    total: torch.Tensor = preds[0].new_zeros(())
    for i, (p, wgt) in enumerate(zip(preds, weights)):
        check_tensor(p, f"pred_flows[{i}]", ("...", 2, "h", "w"))
        g = cast(torch.Tensor, gts[i] if gts is not None else gt_flow)  # gt_flow is a tensor when gts is None
        check_tensor(g, "gt_flow" if gts is None else f"gt_flow[{i}]", ("...", 2, "H", "W"))
        if g.shape[:-3] != p.shape[:-3]:
            raise ValueError(f"gt_flow {tuple(g.shape)} and pred_flows[{i}] {tuple(p.shape)} have different "
                             "leading dims")
        p2 = p.reshape((-1,) + p.shape[-3:])
        g2 = g.reshape((-1,) + g.shape[-3:]).to(p.dtype)
        v2 = None
        if valid is not None and (gts is None or valid.shape[-2:] == g.shape[-2:]):
            v2 = valid.reshape((-1,) + valid.shape[-3:]) if valid.ndim >= 3 else valid
            v2 = _valid_like(v2, g2, "valid")
        g_l, v_l = resample_flow(g2, v2, cast(Tuple[int, int], tuple(p.shape[-2:])))
        err = vector_norm(p2 - g_l, dim=1, keepdim=True)
        n = v_l.sum()
        total = total + wgt * (err * v_l).sum() / n.clamp_min(1)
    return total


@autocast_geometry
def motion_loss(r_pred: Tensors, t_pred: Tensors, r_gt: torch.Tensor, t_gt: torch.Tensor,
                mask: Optional[torch.Tensor] = None, normalize_gt: bool = True) -> torch.Tensor:
    """Motion loss ``sum_l mean ||r^l - r_gt||_2 + ||t^l - t_gt||_2`` (the paper's, levels 3, 2, 1).

    Args:
        r_pred: ``(..., 3)`` axis-angle prediction or a list of them (one per level).
        t_pred: ``(..., 3)`` translation prediction (unit length) or a list aligned with ``r_pred``.
        r_gt: ``(..., 3)`` ground-truth axis-angle.
        t_gt: ``(..., 3)`` ground-truth translation.
        mask: optional ``(...)`` bool mask of elements with a known pose.
        normalize_gt: scale ``t_gt`` to unit length first (scale is unobservable); a zero ``t_gt`` stays zero.

    Returns:
        Scalar loss (mean over valid elements, summed over levels).
    """
    rs, ts = _as_list(r_pred, "r_pred"), _as_list(t_pred, "t_pred")
    if len(rs) != len(ts):
        raise ValueError(f"r_pred has {len(rs)} levels but t_pred has {len(ts)}")
    check_tensor(r_gt, "r_gt", ("...", 3))
    check_tensor(t_gt, "t_gt", ("...", 3))
    if normalize_gt:
        n = t_gt.norm(dim=-1, keepdim=True)
        t_gt = t_gt / torch.where(n > 0, n, torch.ones_like(n))
    m = torch.ones(r_gt.shape[:-1], dtype=r_gt.dtype, device=r_gt.device)
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or mask.shape != r_gt.shape[:-1]:
            raise ValueError(f"mask must have shape {tuple(r_gt.shape[:-1])}, got "
                             f"{tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__}")
        m = mask.to(r_gt.dtype)
    total = r_gt.new_zeros(())
    for i, (r, t) in enumerate(zip(rs, ts)):
        check_tensor(r, f"r_pred[{i}]", ("...", 3))
        check_tensor(t, f"t_pred[{i}]", ("...", 3))
        if r.shape != r_gt.shape or t.shape != t_gt.shape:
            raise ValueError(f"r_pred[{i}] {tuple(r.shape)} / t_pred[{i}] {tuple(t.shape)} must match r_gt "
                             f"{tuple(r_gt.shape)} / t_gt {tuple(t_gt.shape)}")
        e = (r - r_gt).norm(dim=-1) + (t - t_gt).norm(dim=-1)
        total = total + (e * m).sum() / m.sum().clamp_min(1)
    return total


def berhu(x: torch.Tensor) -> torch.Tensor:
    """berHu as printed in the paper: ``|x|`` if ``|x| <= 1`` else ``x^2`` (threshold c = 1)."""
    a = x.abs()
    return torch.where(a <= 1, a, x * x)


def _log_error(log_depth_pred: torch.Tensor, depth_gt: torch.Tensor, mask: Optional[torch.Tensor]
               ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Scale-invariant log error ``d_e (L, 1, h, w)`` and its valid mask at the prediction's resolution."""
    check_tensor(log_depth_pred, "log_depth_pred", ("...", 1, "h", "w"))
    check_tensor(depth_gt, "depth_gt", ("...", 1, "H", "W"), finite=False)
    if log_depth_pred.shape[:-3] != depth_gt.shape[:-3]:
        raise ValueError(f"log_depth_pred {tuple(log_depth_pred.shape)} and depth_gt {tuple(depth_gt.shape)} "
                         "have different leading dims")
    p = log_depth_pred.reshape((-1,) + log_depth_pred.shape[-3:])
    g = depth_gt.reshape((-1,) + depth_gt.shape[-3:]).to(p.dtype)
    m = None if mask is None else mask.reshape((-1,) + mask.shape[-3:]) if mask.ndim >= 3 else mask
    log_g, v = resample_depth(g, m, cast(Tuple[int, int], tuple(p.shape[-2:])))
    n = v.sum((1, 2, 3), keepdim=True)
    alpha = ((log_g - p) * v).sum((1, 2, 3), keepdim=True) / n.clamp_min(1)
    return (p + alpha - log_g) * v, v


@autocast_geometry
def scale_invariant_depth_loss(log_depth_pred: Tensors, depth_gt: torch.Tensor,
                               mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Scale-invariant berHu loss on log depth (the paper's ``L_d``).

    ``d_e = log d + alpha - log d_gt`` with ``alpha`` the mean log ratio over valid pixels (per element), then
    the mean of :func:`berhu` over valid pixels; summed over a list of levels.

    Args:
        log_depth_pred: ``(..., 1, h, w)`` predicted log depth, or a list of levels.
        depth_gt: ``(..., 1, H, W)`` ground-truth depth (0 / non-finite = invalid), resampled to each level by
            masked area averaging of log depth (:func:`resample_depth`).
        mask: optional ``(..., 1, H, W)`` extra valid mask.

    Returns:
        Scalar loss.
    """
    total = None
    for p in _as_list(log_depth_pred, "log_depth_pred"):
        d_e, v = _log_error(p, depth_gt, mask)
        term = (berhu(d_e) * v).sum() / v.sum().clamp_min(1)
        total = term if total is None else total + term
    return cast(torch.Tensor, total)  # _as_list: at least one level


@autocast_geometry
def depth_gradient_loss(log_depth_pred: Tensors, depth_gt: torch.Tensor,
                        mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """L1 loss on the x and y finite differences of the scale-invariant log error (the paper's ``L_g``).

    Differences count only where both neighbouring pixels are valid; the result is the mean over those.

    Args:
        log_depth_pred: ``(..., 1, h, w)`` predicted log depth, or a list of levels.
        depth_gt: ``(..., 1, H, W)`` ground-truth depth.
        mask: optional ``(..., 1, H, W)`` valid mask.

    Returns:
        Scalar loss (summed over levels).
    """
    total = None
    for p in _as_list(log_depth_pred, "log_depth_pred"):
        d_e, v = _log_error(p, depth_gt, mask)
        vx = v[..., :, 1:] * v[..., :, :-1]
        vy = v[..., 1:, :] * v[..., :-1, :]
        gx = (d_e[..., :, 1:] - d_e[..., :, :-1]).abs() * vx
        gy = (d_e[..., 1:, :] - d_e[..., :-1, :]).abs() * vy
        term = (gx.sum() + gy.sum()) / (vx.sum() + vy.sum()).clamp_min(1)
        total = term if total is None else total + term
    return cast(torch.Tensor, total)  # _as_list: at least one level


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Structural similarity over 3x3 windows (reflection padding), as in monodepth2.

    Args:
        x: ``(B, C, H, W)`` image in [0, 1].
        y: ``(B, C, H, W)`` image in [0, 1].

    Returns:
        ``(B, C, H, W)`` SSIM map in [-1, 1] (1 = identical).
    """
    check_tensor(x, "x", ("B", "C", "H", "W"))
    check_tensor(y, "y", ("B", "C", "H", "W"))
    if x.shape != y.shape:
        raise ValueError(f"x {tuple(x.shape)} and y {tuple(y.shape)} must have the same shape")
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    xp, yp = nnf.pad(x, (1, 1, 1, 1), mode="reflect"), nnf.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = nnf.avg_pool2d(xp, 3, 1), nnf.avg_pool2d(yp, 3, 1)
    sxx = nnf.avg_pool2d(xp * xp, 3, 1) - mu_x ** 2
    syy = nnf.avg_pool2d(yp * yp, 3, 1) - mu_y ** 2
    sxy = nnf.avg_pool2d(xp * yp, 3, 1) - mu_x * mu_y
    return ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (sxx + syy + c2))


def warp_by_flow(image: torch.Tensor, flow: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Backward warp: ``out(x) = image(x + flow(x))`` (bilinear, pixel centres at integer coordinates).

    Args:
        image: ``(B, C, H, W)`` target image.
        flow: ``(B, 2, H, W)`` source -> target flow in pixels.

    Returns:
        ``(B, C, H, W)`` warped image and ``(B, 1, H, W)`` float mask of pixels landing inside the image.
    """
    dims = check_tensor(image, "image", ("B", "C", "H", "W"))
    check_tensor(flow, "flow", (dims["B"], 2, dims["H"], dims["W"]))
    H, W = dims["H"], dims["W"]
    ys, xs = torch.meshgrid(torch.arange(H, device=flow.device, dtype=flow.dtype),
                            torch.arange(W, device=flow.device, dtype=flow.dtype), indexing="ij")
    u, v = xs + flow[:, 0], ys + flow[:, 1]
    inside = ((u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)).to(image.dtype)[:, None]
    grid = torch.stack([2 * u / max(W - 1, 1) - 1, 2 * v / max(H - 1, 1) - 1], dim=-1)
    out = nnf.grid_sample(image, grid.to(image.dtype), mode="bilinear", padding_mode="border", align_corners=True)
    return out, inside


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per-pixel monodepth2 photometric error ``alpha (1 - SSIM) / 2 + (1 - alpha) |pred - target|``.

    Args:
        pred: ``(B, C, H, W)`` image (e.g. a target warped into the source).
        target: ``(B, C, H, W)`` reference image.
        alpha: weight of the SSIM term.

    Returns:
        ``(B, 1, H, W)`` error (mean over channels), 0 for identical images.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    sim = ssim(pred, target)  # checks the shapes
    l1 = (pred - target).abs().mean(1, keepdim=True)
    s = ((1 - sim) / 2).clamp(0, 1).mean(1, keepdim=True)
    return alpha * s + (1 - alpha) * l1


@autocast_geometry
def photometric_loss(pred: torch.Tensor, target: torch.Tensor, valid: Optional[torch.Tensor] = None,
                     alpha: float = 0.85) -> torch.Tensor:
    """Mean :func:`photometric_error` over valid pixels (SSIM + L1, as in monodepth2).

    Args:
        pred: ``(B, C, H, W)`` warped image.
        target: ``(B, C, H, W)`` reference image.
        valid: optional ``(B, 1, H, W)`` mask (e.g. the warp's inside mask).
        alpha: weight of the SSIM term.

    Returns:
        Scalar loss (0 without valid pixels).
    """
    err = photometric_error(pred, target, alpha)
    v = _valid_like(valid, err, "valid")
    return (err * v).sum() / v.sum().clamp_min(1)


@autocast_geometry
def edge_aware_smoothness_loss(x: torch.Tensor, image: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """Edge-aware first-order smoothness ``mean |dx x| e^{-|dx I|} + mean |dy x| e^{-|dy I|}`` (monodepth2).

    Args:
        x: ``(B, C, H, W)`` field to smooth (e.g. disparity ``1 / depth``, or a flow).
        image: ``(B, 3, H, W)`` image of the same pixels (its gradients, mean over channels, gate the penalty).
        normalize: divide ``x`` by its per-sample mean absolute value first (monodepth2's mean-normalised
            disparity; makes the loss scale-free).

    Returns:
        Scalar loss.
    """
    dims = check_tensor(x, "x", ("B", "C", "H", "W"))
    check_tensor(image, "image", (dims["B"], None, dims["H"], dims["W"]))
    if normalize:
        x = x / x.abs().mean(dim=(1, 2, 3), keepdim=True).clamp_min(1e-7)
    dx = (x[..., :, 1:] - x[..., :, :-1]).abs()
    dy = (x[..., 1:, :] - x[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()
