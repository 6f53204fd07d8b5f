"""Memory-lean cost volumes: epipolar-aligned (the paper's) and square-window (PWC-Net's, the ablation).

Cost of a source pixel ``x`` and a target position ``p``: ``c = f_src(x)^T f_tgt(p) / C`` with ``f_tgt`` read by
bilinear sampling (``grid_sample``, ``align_corners=True``, zeros outside the image).

No ``(B, C, D, H, W)`` tensor is materialised, neither in the forward pass nor for autograd: the samples are
computed in chunks of ``chunk`` grid positions and recomputed in the backward pass, so the peak memory is
``O(B D H W + B C chunk H W)``. Gradients flow to ``f_src``, ``f_tgt`` and the sampling positions (hence to the
flow and, through ``F``, to the pose).
"""

from __future__ import annotations

from typing import Any, Optional, Tuple

import torch
import torch.nn.functional as nnf

from ._checks import check_batch, check_positive_int, check_tensor
from .camera import normalize_pixels, pixel_grid
from .epipolar import epipolar_grid

__all__ = ["epipolar_cost_volume", "window_cost_volume", "cost_volume_from_grid", "window_grid"]

DEFAULT_CHUNK = 9


def _sample_cost(f_src: torch.Tensor, f_tgt: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Costs for a chunk: grid ``(B, k, H, W, 2)`` pixels -> ``(B, k, H, W)``."""
    B, k, H, W, _ = grid.shape
    Ht, Wt = f_tgt.shape[-2:]
    g = normalize_pixels(grid, Ht, Wt).reshape(B, k * H, W, 2)
    sampled = nnf.grid_sample(f_tgt, g, mode="bilinear", padding_mode="zeros", align_corners=True)
    sampled = sampled.view(B, f_tgt.shape[1], k, H, W)
    return (sampled * f_src.unsqueeze(2)).mean(1)


class _CostVolume(torch.autograd.Function):
    """Chunked correlation with recomputation in backward (first-order gradients)."""

    @staticmethod
    def forward(ctx: Any, f_src: torch.Tensor, f_tgt: torch.Tensor, grid: torch.Tensor,  # type: ignore[override]
                chunk: int) -> torch.Tensor:
        B, D, H, W, _ = grid.shape
        out = f_src.new_empty(B, D, H, W)
        for s in range(0, D, chunk):
            out[:, s:s + chunk] = _sample_cost(f_src, f_tgt, grid[:, s:s + chunk])
        ctx.save_for_backward(f_src, f_tgt, grid)
        ctx.chunk = chunk
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> Tuple[Optional[torch.Tensor], ...]:  # type: ignore[override]
        f_src, f_tgt, grid = ctx.saved_tensors
        need_s, need_t, need_g = ctx.needs_input_grad[:3]
        g_src = torch.zeros_like(f_src) if need_s else None
        g_tgt = torch.zeros_like(f_tgt) if need_t else None
        g_grid = torch.zeros_like(grid) if need_g else None
        D = grid.shape[1]
        fs = f_src.detach().requires_grad_(need_s)
        ft = f_tgt.detach().requires_grad_(need_t)
        for s in range(0, D, ctx.chunk):
            with torch.enable_grad():
                gc = grid[:, s:s + ctx.chunk].detach().requires_grad_(need_g)
                c = _sample_cost(fs, ft, gc)
                inputs = [x for x, n in ((fs, need_s), (ft, need_t), (gc, need_g)) if n]
                grads = torch.autograd.grad(c, inputs, grad[:, s:s + ctx.chunk])
            it = iter(grads)
            if need_s:
                g_src += next(it)
            if need_t:
                g_tgt += next(it)
            if need_g:
                g_grid[:, s:s + ctx.chunk] = next(it)
        return g_src, g_tgt, g_grid, None


def _check_features(f_src: torch.Tensor, f_tgt: torch.Tensor) -> Tuple[int, int, int, int]:
    ss = check_tensor(f_src, "f_src", ("B", "C", "H", "W"))
    st = check_tensor(f_tgt, "f_tgt", ("B", "C", "Ht", "Wt"))
    if ss["C"] != st["C"]:
        raise ValueError(f"f_src and f_tgt must have the same channels, got {ss['C']} and {st['C']}")
    if ss["B"] != st["B"]:
        raise ValueError(f"batch sizes do not match (f_src: {ss['B']}, f_tgt: {st['B']})")
    if f_src.dtype != f_tgt.dtype:
        raise ValueError(f"f_src and f_tgt must have the same dtype, got {f_src.dtype} and {f_tgt.dtype}")
    return ss["B"], ss["C"], ss["H"], ss["W"]


def cost_volume_from_grid(f_src: torch.Tensor, f_tgt: torch.Tensor, grid: torch.Tensor,
                          chunk: int = DEFAULT_CHUNK) -> torch.Tensor:
    """Correlation of source features with target features sampled at arbitrary target positions.

    Args:
        f_src: ``(B, C, H, W)`` source features.
        f_tgt: ``(B, C, Ht, Wt)`` target features.
        grid: ``(B, D, H, W, 2)`` target pixel positions ``(u, v)`` (pixel centres at integers) per source pixel.
        chunk: grid positions sampled at once (memory ``O(B C chunk H W)``; speed only, same result).

    Returns:
        ``(B, D, H, W)`` costs ``f_src(x)^T f_tgt(p) / C``; positions outside the target read zeros.
    """
    B, C, H, W = _check_features(f_src, f_tgt)
    sg = check_tensor(grid, "grid", ("B", "D", "H", "W", 2))
    if (sg["B"], sg["H"], sg["W"]) != (B, H, W):
        raise ValueError(f"grid must have shape (B, D, H, W, 2) = ({B}, D, {H}, {W}, 2), got {tuple(grid.shape)}")
    check_positive_int(chunk, "chunk", allow_zero=False)
    return _CostVolume.apply(f_src, f_tgt, grid.to(f_src.dtype), chunk)


def epipolar_cost_volume(f_src: torch.Tensor, f_tgt: torch.Tensor, flow: torch.Tensor, F: torch.Tensor,
                         h_max: int, v_max: int, chunk: int = DEFAULT_CHUNK) -> torch.Tensor:
    """Cost volume on the epipolar-aligned grid around the regularised flow (the paper's).

    Args:
        f_src: ``(B, C, H, W)`` source features.
        f_tgt: ``(B, C, H, W)`` target features at the same level.
        flow: ``(B, 2, H, W)`` (upsampled) flow in this level's pixels.
        F: ``(B, 3, 3)`` fundamental matrices for this level's pixels (a batch of 1 broadcasts).
        h_max: half range along the epipolar line.
        v_max: half range across it.
        chunk: grid positions sampled at once (speed/memory trade-off only).

    Returns:
        ``(B, (2 h_max + 1)(2 v_max + 1), H, W)``, sample order as :func:`fmgeo.epipolar_grid` (h-major).

    Example:
        >>> f = torch.randn(1, 16, 8, 10)
        >>> K = torch.tensor([[[10., 0., 4.5], [0., 10., 3.5], [0., 0., 1.]]])
        >>> F = fundamental_from_pose(K, K, torch.eye(3)[None], torch.tensor([[1., 0., 0.]]))
        >>> epipolar_cost_volume(f, f, torch.zeros(1, 2, 8, 10), F, 3, 1).shape
        torch.Size([1, 21, 8, 10])
    """
    B, C, H, W = _check_features(f_src, f_tgt)
    sf = check_tensor(flow, "flow", ("B", 2, "H", "W"))
    if (sf["B"], sf["H"], sf["W"]) != (B, H, W):
        raise ValueError(f"flow must have shape ({B}, 2, {H}, {W}) like f_src, got {tuple(flow.shape)}")
    grid = epipolar_grid(flow, F, h_max, v_max)
    return cost_volume_from_grid(f_src, f_tgt, grid.expand(B, -1, -1, -1, -1), chunk)


def window_grid(flow: torch.Tensor, radius: int) -> torch.Tensor:
    """Square search window around ``x + w``: ``(B, (2r+1)^2, H, W, 2)`` target pixel positions.

    Sample index ``k = (dy + r)(2r + 1) + (dx + r)`` (row-major, as PWC-Net's correlation layer).
    """
    sf = check_tensor(flow, "flow", ("B", 2, "H", "W"))
    check_positive_int(radius, "radius")
    x = pixel_grid(sf["H"], sf["W"], device=flow.device, dtype=flow.dtype)
    r = torch.arange(-radius, radius + 1, device=flow.device, dtype=flow.dtype)
    dy, dx = torch.meshgrid(r, r, indexing="ij")
    off = torch.stack([dx.reshape(-1), dy.reshape(-1)], -1).reshape(1, -1, 1, 1, 2)
    return (x + flow).permute(0, 2, 3, 1).unsqueeze(1) + off


def window_cost_volume(f_src: torch.Tensor, f_tgt: torch.Tensor, flow: torch.Tensor, radius: int,
                       chunk: int = DEFAULT_CHUNK) -> torch.Tensor:
    """PWC-Net's square-window cost volume around ``x + w`` (the ablation; levels without a pose).

    Args:
        f_src: ``(B, C, H, W)`` source features.
        f_tgt: ``(B, C, H, W)`` target features.
        flow: ``(B, 2, H, W)`` (upsampled) flow in this level's pixels (zeros for the coarsest level).
        radius: half window size ``r``.
        chunk: grid positions sampled at once.

    Returns:
        ``(B, (2r+1)^2, H, W)``, order ``k = (dy + r)(2r + 1) + (dx + r)``.
    """
    B, C, H, W = _check_features(f_src, f_tgt)
    sf = check_tensor(flow, "flow", ("B", 2, "H", "W"))
    if (sf["B"], sf["H"], sf["W"]) != (B, H, W):
        raise ValueError(f"flow must have shape ({B}, 2, {H}, {W}) like f_src, got {tuple(flow.shape)}")
    return cost_volume_from_grid(f_src, f_tgt, window_grid(flow, radius), chunk)
