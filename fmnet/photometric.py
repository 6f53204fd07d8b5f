"""Photometric checks of a flow: do the images support it (overlap), and does a pure rotation support them as well?

Two questions a flow network cannot answer about its own output, answered by the images:

- **Overlap**: warp the target into the source by the flow and compare 7x7 patches by normalised cross-correlation
  (invariant to gain and offset). The share of the source's textured pixels whose patch matches (NCC above
  :data:`MATCH_NCC`) is the overlap: about 0.4-0.8 for real pairs of one scene, near 0 for unrelated images
  (a kitchen and an office), random noise or a blank image, where a network still returns a smooth flow and a
  confident depth (bench/photometric_checks.py measures both).
- **Translation observability**: fit the pure rotation that best explains the flow
  (:func:`fmgeo.rotation_from_correspondences`), warp the target by that rotation's homography ``K R K^-1`` and
  compare its photometric error with the flow's own warp. Under a pure rotation the rotation warp is exact and beats
  the noisy flow (ratio about 0.5); with a translation it misses the parallax (ratio about 1.5-1.8). A test on the
  flow alone (share of pixels one rotation explains within 1 px, COLMAP's H/E inlier ratio) does not separate the
  two for a network flow whose error is 1.5-3 px on either.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

import fmgeo

__all__ = ["warp_by_flow", "patch_ncc", "flow_overlap", "rotation_photometric_ratio", "support_from_flow", "MATCH_NCC",
           "MIN_OVERLAP", "MAX_ROTATION_RATIO"]

MATCH_NCC = 0.6  # a 7x7 patch whose NCC with the warped target reaches this matches
MIN_OVERLAP = 0.2  # below this share of matched textured pixels the images do not show the same scene
MAX_ROTATION_RATIO = 1.0  # rotation-warp error / flow-warp error at or below this: translation unobservable
_MIN_VAR = 1e-4  # patch variance (grey levels in [0, 1]) below which a patch has no texture to match
_MIN_TEXTURED = 0.01  # below this share of textured source pixels nothing can be matched (overlap 0)


def _grey(x: torch.Tensor) -> torch.Tensor:
    return x.float().mean(1, keepdim=True)


def _check(source: torch.Tensor, target: torch.Tensor, flow: torch.Tensor) -> None:
    for name, x in (("source", source), ("target", target)):
        if not isinstance(x, torch.Tensor) or x.dim() != 4 or x.shape[1] not in (1, 3):
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name} must be a (B, 3, H, W) or (B, 1, H, W) image, got {got}")
    if not isinstance(flow, torch.Tensor) or flow.dim() != 4 or flow.shape[1] != 2:
        got = tuple(flow.shape) if isinstance(flow, torch.Tensor) else type(flow).__name__
        raise ValueError(f"flow must be (B, 2, H, W), got {got}")
    if source.shape[-2:] != flow.shape[-2:] or target.shape[-2:] != flow.shape[-2:] or \
            not source.shape[0] == target.shape[0] == flow.shape[0]:
        raise ValueError(f"source {tuple(source.shape)}, target {tuple(target.shape)} and flow {tuple(flow.shape)} "
                         "must share B, H and W")


def warp_by_flow(image: torch.Tensor, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The target image seen from the source pixels: ``image(x + w(x))``, bilinear.

    Args:
        image: ``(B, C, H, W)`` target image.
        flow: ``(B, 2, H, W)`` source -> target flow in pixels.

    Returns:
        ``(warped (B, C, H, W), inside (B, 1, H, W) bool)``: ``inside`` where ``x + w`` lies in the image.
    """
    B, _, H, W = flow.shape
    pos = fmgeo.pixel_grid(H, W, device=flow.device, dtype=flow.dtype) + flow
    grid = torch.stack([2 * pos[:, 0] / max(W - 1, 1) - 1, 2 * pos[:, 1] / max(H - 1, 1) - 1], -1)
    warped = F.grid_sample(image, grid.to(image.dtype), mode="bilinear", padding_mode="border", align_corners=True)
    inside = ((pos[:, 0] >= 0) & (pos[:, 0] <= W - 1) & (pos[:, 1] >= 0) & (pos[:, 1] <= H - 1))[:, None]
    return warped, inside & torch.isfinite(pos).all(1, keepdim=True)


def _box_mean(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean over the ``(2 radius + 1)^2`` box around every pixel, of the pixels inside the image
    (``avg_pool2d(x, k, 1, radius, count_include_pad=False)``), from an integral image in float64: four reads per
    pixel instead of ``k^2``.

    Args:
        x: ``(B, C, H, W)``.
        radius: box radius.

    Returns:
        ``(B, C, H, W)`` in ``x``'s dtype.
    """
    k = 2 * radius + 1
    H, W = x.shape[-2:]

    def box_sum(v: torch.Tensor) -> torch.Tensor:
        S = F.pad(v, (radius + 1, radius, radius + 1, radius)).cumsum(-1).cumsum(-2)
        return S[..., k:, k:] - S[..., :-k, k:] - S[..., k:, :-k] + S[..., :-k, :-k]

    count = _box_count(H, radius, x.device)[:, None] * _box_count(W, radius, x.device)[None]  # exact integers
    return (box_sum(x.double()) / count).to(x.dtype)


def _box_count(n: int, radius: int, device: torch.device) -> torch.Tensor:
    """``(n,)`` float64: how many of the ``2 radius + 1`` positions around each index lie in ``[0, n)``."""
    i = torch.arange(n, dtype=torch.float64, device=device)
    return (i + radius).clamp(max=n - 1) - (i - radius).clamp(min=0) + 1


def patch_ncc(a: torch.Tensor, b: torch.Tensor, radius: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised cross-correlation of the ``(2 radius + 1)^2`` patches around every pixel of two grey images.

    Args:
        a, b: ``(B, 1, H, W)``.
        radius: patch radius.

    Returns:
        ``(ncc (B, 1, H, W) in [-1, 1], textured (B, 1, H, W) bool)``: ``ncc`` is 0 where either patch has (almost)
        no variance (``textured`` False there).
    """
    ma, mb, maa, mbb, mab = _box_mean(torch.cat([a, b, a * a, b * b, a * b], dim=1), radius).unbind(1)
    ma, mb = ma[:, None], mb[:, None]
    va, vb = maa[:, None] - ma * ma, mbb[:, None] - mb * mb
    cov = mab[:, None] - ma * mb
    textured = (va > _MIN_VAR) & (vb > _MIN_VAR)
    ncc = torch.where(textured, cov / (va * vb).clamp_min(1e-12).sqrt(), torch.zeros_like(cov)).clamp(-1.0, 1.0)
    return ncc, textured


def flow_overlap(source: torch.Tensor, target: torch.Tensor, flow: torch.Tensor,
                 min_ncc: float = MATCH_NCC) -> tuple[torch.Tensor, torch.Tensor]:
    """Where the flow's warp of the target matches the source, and the share of the source it covers.

    Args:
        source: ``(B, 3, H, W)`` in [0, 1]; target: ``(B, 3, H, W)``; flow: ``(B, 2, H, W)`` source -> target.
        min_ncc: NCC of a matching 7x7 patch.

    Returns:
        ``(matched (B, 1, H, W) bool, overlap (B,))``: ``matched`` where ``x + w`` is in the target and the patches
        correlate; ``overlap`` = matched pixels / the source's textured pixels (0 when under 1% of the source has
        texture: nothing to compare).
    """
    _check(source, target, flow)
    s = _grey(source)
    warped, inside = warp_by_flow(_grey(target), flow.float())
    return _overlap_of_warp(s, warped, inside, min_ncc)


def _overlap_of_warp(s: torch.Tensor, warped: torch.Tensor, inside: torch.Tensor,
                     min_ncc: float = MATCH_NCC) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`flow_overlap` from the grey source ``s`` and the flow's warp of the grey target ``(warped, inside)``.

    One :func:`patch_ncc` gives both the match and the source's texture: its ``va`` (the source patches'
    variance) is what ``patch_ncc(s, s)`` would threshold."""
    ma, mb, maa, mbb, mab = _box_mean(torch.cat([s, warped, s * s, warped * warped, s * warped], dim=1),
                                      3).unbind(1)
    va, vb = (maa - ma * ma)[:, None], (mbb - mb * mb)[:, None]
    cov = (mab - ma * mb)[:, None]
    tex_src = va > _MIN_VAR
    textured = tex_src & (vb > _MIN_VAR)
    ncc = torch.where(textured, cov / (va * vb).clamp_min(1e-12).sqrt(), torch.zeros_like(cov)).clamp(-1.0, 1.0)
    matched = inside & textured & (ncc >= min_ncc)
    n_tex = tex_src.flatten(1).float().sum(1)
    frac = matched.flatten(1).float().sum(1) / n_tex.clamp_min(1.0)
    enough = n_tex >= _MIN_TEXTURED * tex_src[0].numel()
    return matched, torch.where(enough, frac.clamp(max=1.0), torch.zeros_like(frac))


def rotation_photometric_ratio(source: torch.Tensor, target: torch.Tensor, flow: torch.Tensor, K: torch.Tensor,
                               max_points: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric error of the best pure rotation's warp over that of the flow's own warp.

    The rotation is fitted to the flow (robust Kabsch on about ``max_points`` pixels that stay in the image); both
    warps are compared with the source (mean absolute grey difference) on the pixels where both land in the target.

    Args:
        source, target: ``(B, 3, H, W)`` in [0, 1]; flow: ``(B, 2, H, W)`` source -> target; K: ``(B, 3, 3)``.
        max_points: pixels used to fit the rotation.

    Returns:
        ``(ratio (B,), R (B, 3, 3))``: ``ratio <= MAX_ROTATION_RATIO`` means a rotation about the camera centre
        explains the images as well as the flow does, so the flow's parallax is noise and the translation is
        unobservable; ``ratio`` is 1 (undecided) where fewer than 8 pixels qualify or the flow's warp is exact.
    """
    _check(source, target, flow)
    B, _, H, W = flow.shape
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != (B, 3, 3):
        got = tuple(K.shape) if isinstance(K, torch.Tensor) else type(K).__name__
        raise ValueError(f"K must be (B, 3, 3) = ({B}, 3, 3), got {got}")
    with torch.no_grad():
        t = _grey(target)
        wf, in_f = warp_by_flow(t, flow.float())
        ratio, R = _rotation_ratio_of_warp(_grey(source), t, flow, K, wf, in_f, max_points)
    return ratio, R.to(flow.dtype if flow.is_floating_point() else torch.float32)


def _rotation_ratio_of_warp(s: torch.Tensor, t: torch.Tensor, flow: torch.Tensor, K: torch.Tensor, wf: torch.Tensor,
                            in_f: torch.Tensor, max_points: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`rotation_photometric_ratio` from the grey images ``s``, ``t`` and the flow's warp of ``t``
    ``(wf, in_f)`` (no graph). Only the strided pixels of the fit are lifted to rays; ``in_f`` is also the fit's
    in-image mask (where ``x + w`` lies in the target)."""
    B, _, H, W = flow.shape
    f = flow.double()
    Kd = K.double()
    Kinv = torch.linalg.inv(Kd)
    stride = max(1, math.ceil(math.sqrt(H * W / max_points)))
    grid = fmgeo.pixel_grid(H, W, device=f.device, dtype=f.dtype)
    # only the strided pixels enter the fit (the others would have weight 0: the same rotation, without
    # sorting every pixel's error in the robust scale)
    gs, fs = grid[..., ::stride, ::stride].expand(B, 2, -1, -1), f[..., ::stride, ::stride]
    ones = torch.ones_like(fs[:, :1]).flatten(2)
    x1 = (Kinv @ torch.cat([gs.flatten(2), ones], 1))[:, :2].transpose(1, 2)
    x2 = (Kinv @ torch.cat([(gs + fs).flatten(2), ones], 1))[:, :2].transpose(1, 2)
    w = in_f[:, 0, ::stride, ::stride].flatten(1).double()
    R = fmgeo.rotation_from_correspondences(x1, x2, w)
    hom = torch.cat([grid.expand(B, 2, H, W), torch.ones_like(f[:, :1])], 1).flatten(2)  # (B, 3, HW)
    p = Kd @ R @ Kinv @ hom
    rot_flow = (p[:, :2] / p[:, 2:].where(p[:, 2:].abs() > 1e-12, torch.full_like(p[:, 2:], 1e-12))
                - hom[:, :2]).reshape(B, 2, H, W)
    wr, in_r = warp_by_flow(t, rot_flow.float())
    both = (in_f & in_r).flatten(1).float()
    ef = ((s - wf).abs().flatten(1) * both).sum(1)
    er = ((s - wr).abs().flatten(1) * both).sum(1)
    ok = (both.sum(1) >= 8) & (w.sum(1) >= 8) & (ef > 1e-9)
    ratio = torch.where(ok, er / ef.clamp_min(1e-12), torch.ones_like(ef))
    return ratio, R


def support_from_flow(source: torch.Tensor, target: torch.Tensor, flow: torch.Tensor, K: torch.Tensor,
                      min_ncc: float = MATCH_NCC, max_points: int = 4096
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`flow_overlap` and :func:`rotation_photometric_ratio` of the same pairs in one pass (the flow's warp
    of the target is made once and shared; the same values as the two calls).

    Args:
        source, target: ``(B, 3, H, W)`` in [0, 1]; flow: ``(B, 2, H, W)`` source -> target; K: ``(B, 3, 3)``.
        min_ncc: see :func:`flow_overlap`; max_points: see :func:`rotation_photometric_ratio`.

    Returns:
        ``(matched (B, 1, H, W) bool, overlap (B,), ratio (B,), R (B, 3, 3))``.
    """
    _check(source, target, flow)
    B = flow.shape[0]
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != (B, 3, 3):
        got = tuple(K.shape) if isinstance(K, torch.Tensor) else type(K).__name__
        raise ValueError(f"K must be (B, 3, 3) = ({B}, 3, 3), got {got}")
    with torch.no_grad():
        s, t = _grey(source), _grey(target)
        wf, in_f = warp_by_flow(t, flow.float())
        matched, overlap = _overlap_of_warp(s, wf, in_f, min_ncc)
        ratio, R = _rotation_ratio_of_warp(s, t, flow, K, wf, in_f, max_points)
    return matched, overlap, ratio, R.to(flow.dtype if flow.is_floating_point() else torch.float32)
