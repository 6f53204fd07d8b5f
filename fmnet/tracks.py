"""Corner tracks at the images' own resolution, started from a flow: Shi-Tomasi corners and pyramidal Lucas-Kanade.

The networks run at a working size (about 320x256) and their flow is off by 1-3 px there on real frames, which is
what limits the pose solved from it. Lucas-Kanade (Bouguet's pyramidal form, translation only, as in OpenCV's
``calcOpticalFlowPyrLK``) refines the flow at corners of the source at the images' own resolution, started at
``corner + flow``, so the network keeps doing the large-motion matching and the tracks add the sub-pixel accuracy.
In plain torch (``grid_sample``), so it needs no OpenCV and runs on any device; where OpenCV is installed the
Lucas-Kanade steps run in ``cv2.calcOpticalFlowPyrLK`` instead (``backend="auto"``; the same corners and checks,
end points within a few thousandths of a pixel, several times faster). :meth:`fmnet.FMD.predict` uses it
(``pose_refine="tracks"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["TRACK_BACKENDS", "TrackPose", "Tracks", "corners_from_image", "grey_from_rgb", "pose_from_tracks",
           "tracks_from_flow", "tracks_from_flows"]

_LUMA = (0.299, 0.587, 0.114)
#: images of more pixels than this have their corners found on the first pyramid level at most this large
CORNER_PIXELS = 1 << 20


def grey_from_rgb(image: torch.Tensor) -> torch.Tensor:
    """``(B, 3, H, W)`` or ``(B, 1, H, W)`` in [0, 1] -> ``(B, 1, H, W)`` luma (float32 at least)."""
    x = image if image.dtype == torch.float64 else image.float()
    if x.shape[1] == 1:
        return x
    return x[:, 0:1] * _LUMA[0] + x[:, 1:2] * _LUMA[1] + x[:, 2:3] * _LUMA[2]


def _box(x: torch.Tensor, size: int) -> torch.Tensor:
    """Mean over a ``size`` square (separable; replicated borders)."""
    r = size // 2
    c = F.pad(F.pad(x, [r, r, r, r], mode="replicate").cumsum(-1), [1, 0, 0, 0])
    c = F.pad((c[..., size:] - c[..., :-size]).cumsum(-2), [0, 0, 1, 0])
    return (c[..., size:, :] - c[..., :-size, :]) / float(size * size)


def _gradients(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Scharr derivatives (OpenCV's for Lucas-Kanade) over 32, ``(B, 1, H, W)`` each, replicated borders.

    Separable: ``[3, 10, 3] / 32`` across, the central difference along (shifted slices, no 3x3 convolution).
    """
    p = F.pad(x, [1, 1, 1, 1], mode="replicate")
    dx = p[..., :, 2:] - p[..., :, :-2]  # (H + 2, W)
    dy = p[..., 2:, :] - p[..., :-2, :]  # (H, W + 2)
    gx = (3.0 * (dx[..., :-2, :] + dx[..., 2:, :]) + 10.0 * dx[..., 1:-1, :]) / 32.0
    gy = (3.0 * (dy[..., :, :-2] + dy[..., :, 2:]) + 10.0 * dy[..., :, 1:-1]) / 32.0
    return gx, gy


def _running_max(x: torch.Tensor, r: int, dim: int) -> torch.Tensor:
    """The maximum over ``[i - r, i + r]`` along ``dim`` (-1 or -2; at the edges the window's part inside), by
    doubling spans: ``log2(2 r + 1)`` elementwise maxima instead of a pooling window per pixel."""
    n = x.shape[dim]
    m = F.pad(x, [r, r] if dim == -1 else [0, 0, r, r], value=float("-inf"))
    span, k = 1, 2 * r + 1
    while span < k:  # m[i] = max over [i, i + span)
        step = min(span, k - span)
        m = torch.maximum(m.narrow(dim, 0, m.shape[dim] - step), m.narrow(dim, step, m.shape[dim] - step))
        span += step
    return m.narrow(dim, 0, n)


def _window_max(x: torch.Tensor, r: int) -> torch.Tensor:
    """The maximum over each ``(2 r + 1)`` square of ``x (..., H, W)`` (the square's part inside the image)."""
    return _running_max(_running_max(x, r, -1), r, -2)


def corners_from_image(grey: torch.Tensor, max_corners: int = 1000, min_distance: int = 3, block_size: int = 7,
                       quality: float = 0.005, border: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Shi-Tomasi corners (the smaller eigenvalue of the structure tensor), strongest first.

    Args:
        grey: ``(1, H, W)`` or ``(H, W)`` image.
        max_corners: most corners returned.
        min_distance: corners are local maxima in a ``(2 min_distance + 1)`` square.
        block_size: side of the box the structure tensor is summed over.
        quality: fewest share of the strongest response a corner needs.
        border: no corner within this many pixels of the image's edge.

    Returns:
        ``(M, 2)`` pixel ``(x, y)`` and ``(M,)`` responses, ``M <= max_corners``.
    """
    g = grey.reshape(1, 1, *grey.shape[-2:])
    gx, gy = _gradients(g)
    a, b, c = _box(gx * gx, block_size), _box(gx * gy, block_size), _box(gy * gy, block_size)
    lam = 0.5 * (a + c) - torch.sqrt((0.5 * (a - c)) ** 2 + b * b)  # the smaller eigenvalue
    H, W = lam.shape[-2:]
    keep = lam == _window_max(lam, min_distance)
    mask = torch.zeros_like(keep)
    if H > 2 * border and W > 2 * border:
        mask[..., border:H - border, border:W - border] = True
    top = lam.amax()
    keep &= mask & (lam > quality * top) & (top > 0)
    resp = torch.where(keep, lam, torch.zeros_like(lam)).flatten()
    k = int(min(max_corners, int(keep.sum())))
    val, idx = resp.topk(k)
    xy = torch.stack([idx % W, idx // W], dim=1).to(grey.dtype)
    return xy, val


def _pyramid(x: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """``levels + 1`` images, each half the last (a 5-tap binomial blur before the subsampling)."""
    out = [x]
    for _ in range(levels):
        p = F.pad(out[-1], [2, 2, 2, 2], mode="reflect")
        p = (p[..., :-4] + p[..., 4:] + 4.0 * (p[..., 1:-3] + p[..., 3:-1]) + 6.0 * p[..., 2:-2]) / 16.0
        p = (p[..., :-4, :] + p[..., 4:, :] + 4.0 * (p[..., 1:-3, :] + p[..., 3:-1, :]) + 6.0 * p[..., 2:-2, :]) / 16.0
        out.append(p[..., ::2, ::2])
    return out


def _sample(img: torch.Tensor, pts: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``img (1, C, H, W)`` at ``pts (M, 2) + offsets (P, 2)``: ``(C, M, P)``."""
    H, W = img.shape[-2:]
    xy = pts[:, None, :] + offsets[None]
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], dtype=img.dtype, device=img.device)
    grid = (xy * scale - 1.0)[None]
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)[0]


def _lk(src_pyr: list[torch.Tensor], tgt_pyr: list[torch.Tensor], grads: list[torch.Tensor], p0: torch.Tensor,
        p1: torch.Tensor, win: int, iterations: int, eps: float, min_eig: float, max_dev: float
        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pyramidal LK of the points ``p0 (M, 2)`` of ``src`` into ``tgt`` from the guesses ``p1``; ``(p1, ok)``.

    A point stops, and fails, once it is more than ``max_dev`` pixels (of the images' own size) from its guess."""
    r = (win - 1) / 2.0
    lin = torch.linspace(-r, r, win, dtype=p0.dtype, device=p0.device)
    oy, ox = torch.meshgrid(lin, lin, indexing="ij")
    offsets = torch.stack([ox.flatten(), oy.flatten()], dim=1)
    levels = len(src_pyr) - 1
    d0 = (p1 - p0) / 2.0 ** levels
    d = d0.clone()
    ok = torch.ones(len(p0), dtype=torch.bool, device=p0.device)
    for lev in range(levels, -1, -1):
        s = 0.5 ** lev
        q0 = p0 * s
        tpl = _sample(torch.cat([src_pyr[lev], grads[lev]], 1), q0, offsets)  # (3, M, P)
        T, gx, gy = tpl[0], tpl[1], tpl[2]
        a, b, c = (gx * gx).sum(1), (gx * gy).sum(1), (gy * gy).sum(1)
        det = a * c - b * b
        lam = 0.5 * (a + c) - torch.sqrt((0.5 * (a - c)) ** 2 + b * b)
        good = (lam / offsets.shape[0] > min_eig) & (det > 0)
        ok &= good if lev == 0 else torch.ones_like(good)
        det = torch.where(good, det, torch.ones_like(det))
        # the step is G^-1 sum(grad (T - I)): the rows of G^-1 [gx; gy] once per level, one product a step
        A = torch.stack([c[:, None] * gx - b[:, None] * gy, a[:, None] * gy - b[:, None] * gx], 1) / det[:, None, None]
        A = A * good[:, None, None]
        guess, reach = d0 * 2.0 ** (levels - lev), max_dev * s  # the guess and the reach at this level
        img = tgt_pyr[lev]
        Hl, Wl = img.shape[-2:]
        scale = torch.tensor([2.0 / max(Wl - 1, 1), 2.0 / max(Hl - 1, 1)], dtype=p0.dtype, device=p0.device)
        base = (q0[:, None, :] + offsets[None]) * scale - 1.0  # (M, P, 2): the window at the corner, normalised
        active = (good & ok).to(p0.dtype)[:, None]
        for _ in range(iterations):  # all points every step (cheaper than indexing the active ones)
            grid = (base + (d * scale)[:, None, :])[None]
            err = T - F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)[0, 0]
            step = (A * err[:, None, :]).sum(-1) * active  # (M, 2); faster than bmm for these shapes on CPUs
            d = d + step
            active = active * (step.abs().amax(dim=1, keepdim=True) > eps)
            if not bool(active.any()):
                break
        far = (d - guess).norm(dim=1) > reach
        ok &= ~far
        if lev > 0:
            d = d * 2.0
    return p0 + d, ok


def _flow_at(flow: torch.Tensor, pts: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``(M, 2)`` flow vectors in pixels of ``H x W`` at the pixels ``pts`` of that size, from a ``(2, h, w)`` flow."""
    h, w = flow.shape[-2:]
    if (h, w) == (H, W):
        xi, yi = pts[:, 0].round().long(), pts[:, 1].round().long()
        return flow[:, yi, xi].t()
    sx, sy = w / W, h / H  # pixel centres: x_small = (x + 0.5) sx - 0.5
    q = torch.stack([(pts[:, 0] + 0.5) * sx - 0.5, (pts[:, 1] + 0.5) * sy - 0.5], 1)
    v = _sample(flow[None], q, torch.zeros(1, 2, dtype=q.dtype, device=q.device))[:, :, 0]  # (2, M)
    return (v / torch.tensor([sx, sy], dtype=v.dtype, device=v.device)[:, None]).t()


#: :func:`tracks_from_flow`'s ``backend`` values
TRACK_BACKENDS = ("auto", "torch", "opencv")


def _has_opencv() -> bool:
    """Whether OpenCV imports (the core install has no OpenCV: the torch steps run there)."""
    try:
        import cv2  # noqa: F401
    except ImportError:
        return False
    return True


def _u8(grey: torch.Tensor):
    """``(1, 1, H, W)`` grey in [0, 1] -> a contiguous ``(H, W)`` uint8 numpy array."""
    return (grey[0, 0].detach().float().clamp(0, 1) * 255.0).round().to(torch.uint8).cpu().numpy()


def _lk_opencv(src, tgt, p0: torch.Tensor, p1: torch.Tensor, win: int, levels: int, iterations: int,
               min_eig: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_lk` by ``cv2.calcOpticalFlowPyrLK`` on 8-bit images (``min_eig`` in this module's units)."""
    import cv2
    import numpy as np

    if len(p0) == 0:
        return p1.clone(), torch.zeros(0, dtype=torch.bool, device=p0.device)
    a = np.array(p0.detach().float().cpu().numpy(), dtype=np.float32, copy=True)
    b = np.array(p1.detach().float().cpu().numpy(), dtype=np.float32, copy=True)  # OpenCV writes into it
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(iterations), 0.01)
    out, st, _ = cv2.calcOpticalFlowPyrLK(src, tgt, a, b, winSize=(win, win), maxLevel=int(levels), criteria=crit,
                                          flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                          minEigThreshold=float(min_eig) * (1e-4 / 1.6e-6))
    q = torch.from_numpy(out.reshape(-1, 2)).to(p0)
    return q, torch.from_numpy(st.reshape(-1) == 1).to(p0.device)


@dataclass
class Tracks:
    """Corner tracks of one image pair: ``src (M, 2)`` and ``tgt (M, 2)`` pixels, ``fb_px (M,)`` round-trip error,
    and the number of ``corners`` tracked (before the checks)."""

    src: torch.Tensor
    tgt: torch.Tensor
    fb_px: torch.Tensor
    corners: int


def tracks_from_flow(source: torch.Tensor, target: torch.Tensor, flow: torch.Tensor, max_corners: int = 500,
                     win: int = 15, levels: int | None = None, iterations: int = 10, fb_px: float = 0.5,
                     max_dev_px: float | None = None, min_eig: float = 1.6e-6, backend: str = "auto") -> Tracks:
    """Corners of ``source`` tracked into ``target`` by pyramidal Lucas-Kanade, started at ``corner + flow``.

    Corners are found at the images' size, or for images of more than :data:`CORNER_PIXELS` pixels on the first
    pyramid level at most that large (the tracks still run at the images' own size). Kept: tracks whose backward
    track (from the tracked point, started at the corner) returns within ``fb_px``,
    that stay within ``max_dev_px`` of the flow's guess and inside the target, and whose window has texture
    (smaller eigenvalue of the window's gradient matrix per pixel above ``min_eig``: OpenCV's test, whose default
    1e-4 is 1.6e-6 in these units, gradients of images in [0, 1]).

    Args:
        source: ``(3, H, W)`` or ``(1, H, W)`` in [0, 1].
        target: same shape as ``source``.
        flow: ``(2, h, w)`` source -> target flow in pixels of its own size (e.g. :attr:`FMDResult.flows` ``[b, n]``,
            or a flow at the networks' working size: it is sampled bilinearly at the corners and scaled to the
            images' pixels).
        max_corners: most corners tracked.
        win: window side in pixels (odd).
        levels: pyramid levels above the images' own (the flow's error must be within about ``win * 2**levels / 2``);
            None: ``max(1, round(log2(r)))`` with ``r`` the images' size over the flow's (a flow from a smaller
            size has its pixel errors multiplied by ``r``).
        iterations: most Gauss-Newton steps per level (a track stops when its step is under 0.01 px).
        fb_px: largest forward-backward error kept.
        max_dev_px: largest distance from ``corner + flow`` kept; None: ``8 max(1, r / 2)`` pixels.
        min_eig: least texture of a window.
        backend: the Lucas-Kanade implementation: ``"torch"`` (this module's, any device), ``"opencv"``
            (``cv2.calcOpticalFlowPyrLK`` on the images as 8-bit grey, the same corners, windows, levels, steps
            and checks: 5-9x faster on a CPU, end points within 0.002-0.005 px of the torch tracker's,
            ``bench/tracks_vs_opencv.py``) or ``"auto"`` (OpenCV where it is installed and the images are on the
            CPU, else torch).

    Returns:
        :class:`Tracks` (float32 or float64, the images' dtype).

    Raises:
        ValueError: shapes that do not match.
    """
    if source.dim() != 3 or source.shape != target.shape or source.shape[0] not in (1, 3):
        raise ValueError(f"source and target must be (3, H, W) or (1, H, W) of one shape, got "
                         f"{tuple(source.shape)} and {tuple(target.shape)}")
    return tracks_from_flows(source, target[None], flow[None], max_corners, win, levels, iterations, fb_px,
                             max_dev_px, min_eig, backend)[0]


def tracks_from_flows(source: torch.Tensor, targets: torch.Tensor, flows: torch.Tensor, max_corners: int = 500,
                      win: int = 15, levels: int | None = None, iterations: int = 10, fb_px: float = 0.5,
                      max_dev_px: float | None = None, min_eig: float = 1.6e-6,
                      backend: str = "auto") -> list[Tracks]:
    """:func:`tracks_from_flow` of one source into several targets: the source's corners, pyramid and gradients
    are computed once. ``targets (N, C, H, W)``, ``flows (N, 2, h, w)`` (one size); one :class:`Tracks` per target,
    each equal to :func:`tracks_from_flow`'s for that target.

    Raises:
        ValueError: shapes that do not match, ``win`` even or below 3, an unknown ``backend``, ``levels < 0``.
    """
    if source.dim() != 3 or source.shape[0] not in (1, 3) or targets.dim() != 4 or \
            tuple(targets.shape[1:]) != tuple(source.shape):
        raise ValueError(f"source must be (3, H, W) or (1, H, W) and targets (N, ...) of its shape, got "
                         f"{tuple(source.shape)} and {tuple(targets.shape)}")
    if flows.dim() != 4 or flows.shape[0] != targets.shape[0] or flows.shape[1] != 2 or min(flows.shape[-2:]) < 2:
        raise ValueError(f"flow must be (2, h, w) per target, got {tuple(flows.shape)} for {targets.shape[0]} "
                         "target(s)")
    if win < 3 or win % 2 == 0:
        raise ValueError(f"win must be odd and >= 3, got {win}")
    if backend not in TRACK_BACKENDS:
        raise ValueError(f"backend must be one of {TRACK_BACKENDS}, got {backend!r}")
    use_cv = backend == "opencv" or (backend == "auto" and source.device.type == "cpu" and _has_opencv())
    H, W = source.shape[-2:]
    r = max(1.0, H / flows.shape[-2], W / flows.shape[-1])
    levels = max(1, round(math.log2(r))) if levels is None else int(levels)
    max_dev_px = 8.0 * max(1.0, r / 2.0) if max_dev_px is None else float(max_dev_px)
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    corner_level = max(0, math.ceil(0.5 * math.log2(H * W / CORNER_PIXELS))) if H * W > CORNER_PIXELS else 0
    with torch.no_grad():
        gs = grey_from_rgb(source[None])
        dt = gs.dtype
        sp_all = _pyramid(gs, corner_level if use_cv else max(levels, corner_level))
        f = 2 ** corner_level
        corners0, _ = corners_from_image(sp_all[corner_level][0], max_corners=max_corners,
                                         border=-(-(win // 2 + 1) // f))
        corners0 = corners0 * f
        if len(corners0) == 0:
            e = torch.zeros(0, 2, dtype=dt, device=gs.device)
            return [Tracks(e, e.clone(), torch.zeros(0, dtype=dt, device=gs.device), 0) for _ in range(len(targets))]
        if use_cv:
            su = _u8(gs)
        else:
            sp = sp_all[:levels + 1]
            sg = [torch.cat(_gradients(x), 1) for x in sp]
        out = []
        for target, flow in zip(targets, flows):
            gt = grey_from_rgb(target[None])
            p0 = corners0
            guess = p0 + _flow_at(flow.to(dt), p0, H, W)
            if use_cv:
                tu = _u8(gt)
                p1, ok = _lk_opencv(su, tu, p0, guess, win, levels, iterations, min_eig)
            else:
                tp = _pyramid(gt, levels)
                p1, ok = _lk(sp, tp, sg, p0, guess, win, iterations, 0.01, min_eig, max_dev_px)
            inside = (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
            keep = ok & inside & ((p1 - guess).norm(dim=1) < max_dev_px) & torch.isfinite(p1).all(dim=1)
            p0, p1 = p0[keep], p1[keep]  # the backward tracks of the forward ones that held (each on its own)
            if use_cv:
                back, okb = _lk_opencv(tu, su, p1, p0.clone(), win, levels, iterations, min_eig)
            else:
                tg = [torch.cat(_gradients(x), 1) for x in tp]
                back, okb = _lk(tp, sp, tg, p1, p0.clone(), win, iterations, 0.01, min_eig, max_dev_px)
            fb = (back - p0).norm(dim=1)
            keep = okb & (fb < fb_px)
            out.append(Tracks(p0[keep], p1[keep], fb[keep], len(corners0)))
        return out


@dataclass
class TrackPose:
    """A relative pose solved on tracks: ``R (3, 3)``, unit ``t (3,)``, ``inliers`` and the ``mask (M,)`` of them."""

    R: torch.Tensor
    t: torch.Tensor
    inliers: int
    mask: torch.Tensor


def _calibrated(px: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    Ki = torch.linalg.inv(K.double())
    return (px.double() @ Ki[:2, :2].t() + Ki[:2, 2])[None]


def pose_from_tracks(src_px: torch.Tensor, tgt_px: torch.Tensor, K: torch.Tensor,
                     init: tuple[torch.Tensor, torch.Tensor] | None = None, threshold_px: float = 1.0,
                     hypotheses: int = 256, refine_steps: int = 10, seed: int = 0) -> TrackPose:
    """The relative pose ``T_tgt_src`` of point tracks: the best of RANSAC 8-point hypotheses and ``init``, refined.

    Candidates: ``hypotheses`` essential matrices of random 8-point subsets (one batched solve, a seeded generator:
    the same tracks give the same pose) and the pose ``init`` if given. The one with the most tracks within
    ``threshold_px`` (Sampson distance, in pixels of the focal length's mean) is refined by Gauss-Newton steps
    on the robust Sampson error of its inliers (:func:`fmgeo.refine_pose_sampson`) and its sign chosen by the
    cheirality vote; the inliers are counted again with the refined pose.

    Args:
        src_px: ``(M, 2)`` source pixels, ``M >= 8``.
        tgt_px: ``(M, 2)`` target pixels.
        K: ``(3, 3)`` intrinsics of both images.
        init: optional ``(R (3, 3), t (3,))`` candidate (e.g. the network's pose).
        threshold_px: inlier threshold.
        hypotheses: random 8-point subsets.
        refine_steps: Gauss-Newton steps on the inliers.
        seed: the subsets' generator seed.

    Returns:
        :class:`TrackPose` in float64.

    Raises:
        ValueError: shapes that do not match, or fewer than 8 tracks.
    """
    import fmgeo
    from kornia.geometry.epipolar import cross_product_matrix as _skew

    if src_px.dim() != 2 or src_px.shape[-1] != 2 or src_px.shape != tgt_px.shape:
        raise ValueError(f"src_px and tgt_px must be (M, 2) of one shape, got {tuple(src_px.shape)} and "
                         f"{tuple(tgt_px.shape)}")
    M = src_px.shape[0]
    if M < 8:
        raise ValueError(f"pose_from_tracks needs at least 8 tracks, got {M}")
    with torch.no_grad():
        x1, x2 = _calibrated(src_px, K), _calibrated(tgt_px, K)
        f = float(0.5 * (K[0, 0] + K[1, 1]))
        thr2 = (threshold_px / f) ** 2
        g = torch.Generator(device="cpu").manual_seed(int(seed))
        idx = (-torch.rand(hypotheses, M, generator=g)).topk(8, dim=1).indices.to(x1.device)  # argsort's first 8
        s1, s2 = x1[0][idx], x2[0][idx]  # (H, 8, 2)
        E = fmgeo.essential_from_correspondences(s1, s2, iterations=1)
        Es = [E]
        if init is not None:
            R0, t0 = init[0].double().reshape(1, 3, 3), init[1].double().reshape(1, 3)
            Es.append(_skew(t0 / t0.norm().clamp_min(1e-12)) @ R0)
        E = torch.cat(Es)
        E = torch.where(torch.isfinite(E).all(-1).all(-1)[:, None, None], E, torch.zeros_like(E))
        d2 = fmgeo.sampson_distance(x1.expand(len(E), M, 2), x2.expand(len(E), M, 2), E)
        d2 = torch.where(torch.isfinite(d2), d2, torch.full_like(d2, float("inf")))
        count = (d2 < thr2).sum(1)
        count = torch.where((E.abs().amax((-1, -2)) > 0), count, torch.zeros_like(count))
        best = int(count.argmax())
        mask = d2[best] < thr2
        if int(mask.sum()) < 8:
            mask = torch.ones(M, dtype=torch.bool, device=x1.device)
        xi1, xi2 = x1[:, mask], x2[:, mask]
        R, t = fmgeo.motion_from_essential(E[best:best + 1], xi1, xi2)
        R, t = fmgeo.refine_pose_sampson(xi1, xi2, R, t, steps=refine_steps, sigma=threshold_px / f)
        R, t = fmgeo.motion_from_essential(_skew(t) @ R, xi1, xi2)
        d2 = fmgeo.sampson_distance(x1, x2, _skew(t) @ R)[0]
        mask = d2 < thr2
    return TrackPose(R[0], t[0], int(mask.sum()), mask)
