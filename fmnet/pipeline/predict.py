"""One source through the network, with every output on one scale.

Two views fix the translation only up to scale: the network predicts each target's translation with unit length.
:func:`predict_views` makes the first target's translation the unit (or the known baseline) and fits the lengths of
the other targets' translations to the depth and their flow (:func:`translation_scales`), so that depth and all
poses of a source share one unit.
"""

from __future__ import annotations

import logging
import math

import torch

from fmgeo import pixel_grid, unproject_depth

__all__ = ["predict_views", "translation_scales"]

log = logging.getLogger("fmnet.pipeline")


def track_images(full: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None, device: torch.device,
                  derotate: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """``FMD.predict``'s ``track_images`` from one source's full-resolution views (None with derotated passes)."""
    if full is None or derotate:
        return None
    src, tgt, K = full
    return (src[None].float().to(device), tgt[None].float().to(device), K[None].float().to(device))


def predict_views(model, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                  baseline: float | None = None, T_known: torch.Tensor | None = None,
                  known: torch.Tensor | None = None, precision: str | None = None,
                  motion_prior: str | None = None, derotate: int = 0,
                  full: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run ``model.predict`` on one source and put all its outputs on one scale.

    The first target's translation has length 1 (``baseline`` with ``baseline`` given) and the depth is in the
    same unit; the other targets' translations are scaled by :func:`translation_scales`, except known ones, which
    keep their length relative to the first target's.

    Args:
        model: an :class:`fmnet.FMD`.
        source: ``(3, H, W)`` in ``[0, 1]``; ``targets``: ``(N, 3, H, W)``; ``K``: ``(3, 3)`` of these pixels.
        baseline: length of the first target's translation (metres), or ``None``.
        T_known: optional ``(N, 4, 4)`` poses ``T_tgt_src`` replacing the network's where ``known``.
        known: optional ``(N,)`` bool (default: all of ``T_known``).
        precision: ``"fp32"``, ``"bf16"``, ``"auto"`` or None (the model's ``default_precision``), as
            :meth:`fmnet.FMD.predict` takes it.
        motion_prior: :meth:`fmnet.FMD.predict`'s (None or ``"forward"``), for the targets without a known pose.
        derotate: :meth:`fmnet.FMD.predict`'s, where some target has no known pose (0 = off).
        full: the same views at their own resolution ``(source (3, H, W), targets (N, 3, H, W), K (3, 3))``, where
            the corner tracks of predict's pose run (``FMD.predict``'s ``track_images``); None: on these images.

    Returns:
        ``(depth (1, H, W) float32, flows (N, 2, H, W) float32, T_tgt_src (N, 4, 4) float64)`` on the CPU.

    Raises:
        ValueError: known poses of the wrong shape or with non-finite values, and what ``predict`` refuses.
    """
    device = next(model.parameters()).device
    extra = {}
    n = targets.shape[0]
    if T_known is not None:
        if tuple(T_known.shape) != (n, 4, 4):
            raise ValueError(f"known poses: expected ({n}, 4, 4) for {n} target(s), got {tuple(T_known.shape)}")
        known = torch.ones(n, dtype=torch.bool) if known is None else known.bool().reshape(n)
        if not bool(torch.isfinite(T_known[known]).all()):
            raise ValueError("known poses contain non-finite values")
        extra = {"T_tgt_src": T_known[None].float().to(device), "pose_known": known[None].to(device)}
    if T_known is not None and bool(known.all()):
        derotate = 0  # every pose is given: nothing to turn back
    res = model.predict(source[None].to(device), targets[None].to(device), K[None].float().to(device),
                        precision=precision, working_size=None, motion_prior=motion_prior, derotate=derotate,
                        track_images=track_images(full, device, derotate),
                        **extra)  # the pipeline chose the size
    depth, flows = res.depth[0].float().cpu(), res.flows[0].float().cpu()
    R, t = res.R[0].double().cpu(), res.t[0].double().cpu()
    unit = t[0].norm().clamp_min(1e-12)
    t = t / unit  # the first target's translation is the unit
    if T_known is not None and bool(known[0]):
        depth = depth / float(unit)  # the network returned depth in the units of the known translation
    if t.shape[0] > 1:  # the first target fixes the scale; the others are fitted to the depth
        fit = torch.ones(n, dtype=torch.bool) if T_known is None or not bool(known[0]) else ~known
        fit[0] = False
        scales = torch.ones(n, dtype=torch.float64)
        if bool(fit.any()):
            scales[fit] = translation_scales(depth, flows[fit], K, R[fit], t[fit])
        t = t * scales[:, None]
    if baseline is not None:
        depth, t = depth * float(baseline), t * float(baseline)
    T = torch.eye(4, dtype=torch.float64).repeat(t.shape[0], 1, 1)
    T[:, :3, :3], T[:, :3, 3] = R, t
    return depth, flows, T


def translation_scales(depth: torch.Tensor, flows: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                       t: torch.Tensor, max_pixels: int = 20000) -> torch.Tensor:
    """Per target, the factor ``s`` making ``s t`` agree with the depth and the flow (least squares).

    The target pixel of a source pixel with 3-D point ``X`` is ``x + w = pi(K (R X + s t))``; writing
    ``a = K R X`` and ``b = K t``, each coordinate gives the linear equation ``s (b_u - u b_z) = u a_z - a_u``
    (same for v). ``s`` is solved over valid pixels, then once more without the residuals above 3 median absolute
    deviations.

    Args:
        depth: ``(1, H, W)`` source depth (0 = invalid).
        flows: ``(N, 2, H, W)`` source -> target flow in pixels.
        K: ``(3, 3)`` intrinsics.
        R: ``(N, 3, 3)`` rotations, ``t``: ``(N, 3)`` translations of ``T_tgt_src``.
        max_pixels: pixels used (an even subsample of the valid ones).

    Returns:
        ``(N,)`` float64 factors; 1 for a target where the problem is degenerate (no valid pixel, or translation
        along every ray).
    """
    d = depth.detach().double().cpu().reshape(1, 1, *depth.shape[-2:])
    Kd = K.detach().double().cpu().reshape(1, 3, 3)
    H, W = d.shape[-2:]
    X = unproject_depth(d, Kd)[0].reshape(3, -1)  # (3, HW)
    valid = (d.reshape(-1) > 0) & torch.isfinite(d.reshape(-1))
    idx = valid.nonzero().squeeze(1)
    if idx.numel() > max_pixels:
        idx = idx[torch.linspace(0, idx.numel() - 1, max_pixels).long()]
    grid = pixel_grid(H, W, dtype=torch.float64).reshape(2, -1)
    scales = torch.ones(flows.shape[0], dtype=torch.float64)
    if idx.numel() < 10:
        return scales
    for i in range(flows.shape[0]):
        xt = grid[:, idx] + flows[i].detach().double().cpu().reshape(2, -1)[:, idx]  # (2, M)
        a = Kd[0] @ R[i].detach().double().cpu() @ X[:, idx]  # (3, M)
        b = Kd[0] @ t[i].detach().double().cpu().reshape(3, 1)  # (3, 1)
        c = torch.cat([b[0] - xt[0] * b[2], b[1] - xt[1] * b[2]])
        e = torch.cat([xt[0] * a[2] - a[0], xt[1] * a[2] - a[1]])
        ok = torch.isfinite(c) & torch.isfinite(e)
        c, e = c[ok], e[ok]
        for _ in range(2):
            den = (c * c).sum()
            if not den > 1e-9 * max(c.numel(), 1):
                break
            s = (c * e).sum() / den
            r = (c * s - e).abs()
            mad = r.median()
            keep = r <= 3.0 * mad + 1e-12
            scales[i] = s
            c, e = c[keep], e[keep]
        if not (math.isfinite(float(scales[i])) and float(scales[i]) > 0):
            log.warning("translation %d: its length is not recoverable from depth and flow (got %.3g); kept 1",
                        i + 1, float(scales[i]))
            scales[i] = 1.0
    return scales
