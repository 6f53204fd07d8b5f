"""Memory-lean cost volumes: epipolar-aligned (the paper's) and square-window (PWC-Net's, the ablation).

Cost of a source pixel ``x`` and a target position ``p``: ``c = f_src(x)^T f_tgt(p) / C`` with ``f_tgt`` read by
bilinear sampling (``grid_sample``, ``align_corners=True``, zeros outside the image).

No ``(B, C, D, H, W)`` tensor is materialised, neither in the forward pass nor for autograd: custom autograd
functions sample ``chunk`` grid positions at a time and re-sample them in the backward pass. The epipolar and
window volumes go further and keep only the per-pixel lattice ``center + a d_a + b d_b`` (three ``(B, 2, H, W)``
maps), rebuilding each chunk's positions on the fly, so not even a ``(B, D, H, W, 2)`` grid is stored. Peak
memory is ``O(B D H W + B C chunk H W)``, i.e. ``O(B D H W + B C H W)`` with the default chunk. Gradients flow
to ``f_src``, ``f_tgt`` and the sampling positions (hence to the flow and, through ``F``, to the pose).
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Tuple, cast

import torch
import torch.nn.functional as nnf

from ._amp import autocast_device, autocast_geometry, geometry_dtype, no_autocast
from ._checks import check_positive_int, check_tensor
from .camera import normalize_pixels, pixel_grid
from .epipolar import epipolar_directions, regularize_flow

__all__ = ["epipolar_cost_volume", "window_cost_volume", "cost_volume_from_grid", "window_grid", "default_chunk",
           "normalize_features"]


def normalize_features(f: torch.Tensor, eps: float = 1e-6, scale: Optional[float] = None) -> torch.Tensor:
    """Unit-length features along the channels, ``f / max(|f|_2, eps)`` (times ``scale``), in one fused pass.

    The same values and gradients as ``torch.nn.functional.normalize(f, dim=1, eps=eps)``, but computed as
    ``f * rsqrt(max(sum_c f_c^2, eps^2))``: a plain sum over the channels instead of ``linalg_vector_norm``,
    which on CPU reduces the channel dimension of an NCHW map 5-15x slower (measured in docs/performance.md).
    Under autocast the norm is accumulated in float32 and the result has ``f``'s dtype.

    Args:
        f: ``(B, C, H, W)`` features (any float dtype, any memory format).
        eps: lower bound of the norm.
        scale: optional factor of the result (e.g. ``sqrt(C)`` for costs on the scale of raw features).

    Returns:
        ``(B, C, H, W)`` in ``f``'s dtype.
    """
    check_tensor(f, "f", ("B", "C", "H", "W"), finite=False)
    f32 = f.float() if f.dtype in (torch.float16, torch.bfloat16) else f
    inv = torch.rsqrt((f32 * f32).sum(1, keepdim=True).clamp_min(eps * eps))
    if scale is not None:
        inv = inv * scale
    return (f32 * inv).to(f.dtype)



def default_chunk(D: int, C: int) -> int:
    """Grid positions sampled at once by default: ``max(1, D // C)``.

    A chunk then holds ``chunk * C <= max(C, D)`` values per pixel, so the peak memory stays
    ``O(B D H W + B C H W)`` with a small constant; on CPU small chunks are also the fastest (cache-friendly).
    """
    return max(1, D // max(C, 1))


def _pixel_scale(Ht: int, Wt: int) -> Tuple[float, float]:
    """d(normalised)/d(pixel) of :func:`fmgeo.normalize_pixels` (``align_corners=True``) for ``(u, v)``."""
    return (2.0 / (Wt - 1) if Wt > 1 else 0.0), (2.0 / (Ht - 1) if Ht > 1 else 0.0)


def _sample(f_tgt: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    return nnf.grid_sample(f_tgt, g, mode="bilinear", padding_mode="zeros", align_corners=True)


def _forward_chunks(f_src: torch.Tensor, f_tgt: torch.Tensor, D: int, chunk: int,
                    grid_of: Callable[[int, int], torch.Tensor]) -> torch.Tensor:
    """Costs ``(B, D, H, W)``; ``grid_of(s, k)`` gives the ``grid_sample`` grid ``(B, k H, W, 2)`` (normalised
    coordinates) of samples s..s+k."""
    B, C, H, W = f_src.shape
    out = f_src.new_empty(B, D, H, W)
    fs = (f_src * (1.0 / C)).unsqueeze(2)  # the 1 / C of every cost, applied once
    for s in range(0, D, chunk):
        k = min(chunk, D - s)
        sampled = _sample(f_tgt, grid_of(s, k)).view(B, C, k, H, W)
        out[:, s:s + k] = sampled.mul_(fs).sum(1)
    return out


def _backward_chunks(grad: torch.Tensor, f_src: torch.Tensor, f_tgt: torch.Tensor, chunk: int,
                     grid_of: Callable[[int, int], torch.Tensor], need_s: bool, need_t: bool,
                     grid_grad: Optional[Callable[[int, int, torch.Tensor], None]]
                     ) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
    """Re-sample chunk by chunk; returns the feature gradients and hands each chunk's gradient with respect to
    the *normalised* grid, ``(B, k, H, W, 2)``, to ``grid_grad(s, k, g)``."""
    B, D, H, W = grad.shape
    C = f_tgt.shape[1]
    grad = grad * (1.0 / C)  # the 1 / C of every cost, applied once
    g_src = torch.zeros_like(f_src) if need_s else None
    g_tgt = torch.zeros_like(f_tgt) if need_t else None
    need_g = grid_grad is not None
    fs = f_src.unsqueeze(2)
    for s in range(0, D, chunk):
        k = min(chunk, D - s)
        g = grid_of(s, k)
        gk = grad[:, s:s + k].unsqueeze(1)  # (B, 1, k, H, W)
        if g_src is not None:  # need_s
            g_src += (_sample(f_tgt, g).view(B, C, k, H, W) * gk).sum(2)
        if need_t or need_g:
            g_out = (fs * gk).reshape(B, C, k * H, W)
            gi, gg = torch.ops.aten.grid_sampler_2d_backward(g_out, f_tgt, g, 0, 0, True, [need_t, need_g])
            if g_tgt is not None:  # need_t
                g_tgt += gi
            if grid_grad is not None:  # need_g
                grid_grad(s, k, gg.view(B, k, H, W, 2))
    return g_src, g_tgt


def _to_grid_layout(x: torch.Tensor) -> torch.Tensor:
    """``(B, 2, H, W)`` -> contiguous ``(B, H, W, 2)`` (the layout of a ``grid_sample`` grid)."""
    return x.permute(0, 2, 3, 1).contiguous()


class _GridCostVolume(torch.autograd.Function):
    """Cost volume at explicit positions ``grid (B, D, H, W, 2)``; backward re-samples chunk by chunk."""

    @staticmethod
    def forward(ctx: Any, f_src: torch.Tensor, f_tgt: torch.Tensor, grid: torch.Tensor,
                chunk: int) -> torch.Tensor:
        ctx.save_for_backward(f_src, f_tgt, grid)
        ctx.chunk = chunk
        return _forward_chunks(f_src, f_tgt, grid.shape[1], chunk, _explicit(grid, *f_tgt.shape[-2:]))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> Tuple[Optional[torch.Tensor], ...]:
        f_src, f_tgt, grid = ctx.saved_tensors
        need_s, need_t, need_g = ctx.needs_input_grad[:3]
        g_grid = torch.empty_like(grid) if need_g else None
        Ht, Wt = f_tgt.shape[-2:]
        dn = torch.tensor(_pixel_scale(Ht, Wt), dtype=grid.dtype, device=grid.device)

        def store(s: int, k: int, gg: torch.Tensor) -> None:
            torch.mul(gg, dn, out=cast(torch.Tensor, g_grid)[:, s:s + k])  # stored only when need_g

        g_src, g_tgt = _backward_chunks(grad, f_src, f_tgt, ctx.chunk, _explicit(grid, Ht, Wt),
                                        need_s, need_t, store if need_g else None)
        return g_src, g_tgt, g_grid, None


def _explicit(grid: torch.Tensor, Ht: int, Wt: int) -> Callable[[int, int], torch.Tensor]:
    """``grid_of(s, k)`` for explicit pixel positions ``(B, D, H, W, 2)``."""
    B, _, H, W, _ = grid.shape

    def grid_of(s: int, k: int) -> torch.Tensor:
        return normalize_pixels(grid[:, s:s + k], Ht, Wt).reshape(B, k * H, W, 2)
    return grid_of


class _LatticeCostVolume(torch.autograd.Function):
    """Cost volume on a per-pixel lattice ``p_k = center + a_k d_a + b_k d_b``.

    Only ``center``, ``d_a``, ``d_b`` ``(B, 2, H, W)`` (or broadcastable, e.g. ``(1, 2, 1, 1)`` for the constant
    axes of a window) and the ``(D, 2)`` offsets ``(a_k, b_k)`` are kept. They are converted once per call to
    ``grid_sample`` coordinates in the grid layout ``(B, H, W, 2)``, so each chunk's grid is a single fused
    ``center + a d_a + b d_b`` and no ``(B, D, H, W, 2)`` grid is stored. Gradients reach the features and
    ``center``, ``d_a``, ``d_b`` (hence the flow and the pose).
    """

    @staticmethod
    def forward(ctx: Any, f_src: torch.Tensor, f_tgt: torch.Tensor, center: torch.Tensor,
                d_a: torch.Tensor, d_b: torch.Tensor, offsets: torch.Tensor, chunk: int) -> torch.Tensor:
        ctx.save_for_backward(f_src, f_tgt, center, d_a, d_b, offsets)
        ctx.chunk = chunk
        grid_of = _lattice(center, d_a, d_b, offsets, *f_tgt.shape[-2:])
        return _forward_chunks(f_src, f_tgt, offsets.shape[0], chunk, grid_of)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> Tuple[Optional[torch.Tensor], ...]:
        f_src, f_tgt, center, d_a, d_b, offsets = ctx.saved_tensors
        need_s, need_t, need_c, need_a, need_b = ctx.needs_input_grad[:5]
        B, _, H, W = grad.shape
        gshape = (B, H, W, 2)
        # gradients in the normalised grid layout, converted to pixels and (B, 2, H, W) once at the end
        g_c = center.new_zeros(gshape) if need_c else None
        g_a = center.new_zeros(gshape) if need_a else None
        g_b = center.new_zeros(gshape) if need_b else None
        off = offsets.tolist()

        def accumulate(s: int, k: int, gg: torch.Tensor) -> None:
            for j in range(k):
                gj = gg[:, j]
                a, b = off[s + j]
                if g_c is not None:  # need_c
                    g_c.add_(gj)
                if g_a is not None and a != 0:  # need_a
                    g_a.add_(gj, alpha=a)
                if g_b is not None and b != 0:  # need_b
                    g_b.add_(gj, alpha=b)

        any_g = need_c or need_a or need_b
        Ht, Wt = f_tgt.shape[-2:]
        g_src, g_tgt = _backward_chunks(grad, f_src, f_tgt, ctx.chunk,
                                        _lattice(center, d_a, d_b, offsets, Ht, Wt),
                                        need_s, need_t, accumulate if any_g else None)
        dn = torch.tensor(_pixel_scale(Ht, Wt), dtype=center.dtype, device=center.device)

        def to_pixels(g: Optional[torch.Tensor], like: torch.Tensor) -> Optional[torch.Tensor]:
            if g is None:
                return None
            g = (g * dn).permute(0, 3, 1, 2)
            return _sum_to(g, like.shape)

        return (g_src, g_tgt, to_pixels(g_c, center), to_pixels(g_a, d_a), to_pixels(g_b, d_b), None, None)


def _sum_to(g: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Reduce a broadcast gradient ``g`` to ``shape``."""
    if g.shape == shape:
        return g.contiguous()
    dims = [i for i, (a, b) in enumerate(zip(g.shape, shape)) if b == 1 and a != 1]
    return g.sum(dim=dims, keepdim=True).expand(shape).contiguous() if dims else g.expand(shape).contiguous()


def _lattice(center: torch.Tensor, d_a: torch.Tensor, d_b: torch.Tensor, offsets: torch.Tensor, Ht: int,
             Wt: int) -> Callable[[int, int], torch.Tensor]:
    """``grid_of(s, k)``: the normalised ``grid_sample`` grid ``(B, k H, W, 2)`` of lattice samples s..s+k.

    The lattice maps are normalised and put in the grid layout once (``c_n = center * scale + offset``,
    ``a_n = d_a * scale``, ``b_n = d_b * scale``); a chunk is then ``c_n + a_k a_n + b_k b_n``.
    """
    B = center.shape[0]
    H, W = center.shape[-2:]
    sx, sy = _pixel_scale(Ht, Wt)
    scale = center.new_tensor([sx, sy])
    shift = center.new_tensor([-1.0 if Wt > 1 else 0.0, -1.0 if Ht > 1 else 0.0])
    c_n = torch.addcmul(shift, _to_grid_layout(center), scale)  # (B, H, W, 2)
    a_n = _to_grid_layout(d_a) * scale  # (B or 1, H or 1, W or 1, 2)
    b_n = _to_grid_layout(d_b) * scale
    off: list[list[float]] = offsets.tolist()
    # one sample at a time (the default chunk on CPU): c_n + a a_n is shared by a row of the lattice and b b_n by a
    # column, so each sample is one addition; the same operations in the same order, hence the same values
    rows: dict[float, torch.Tensor] = {}
    cols: dict[float, torch.Tensor] = {}

    def grid_of(s: int, k: int) -> torch.Tensor:
        if k == 1:
            a, b = off[s]
            if a not in rows:
                rows[a] = c_n + a * a_n
            if b not in cols:
                cols[b] = b * b_n
            return (rows[a] + cols[b]).expand(B, H, W, 2)
        o = offsets[s:s + k].to(c_n.dtype)
        g = (c_n.unsqueeze(1) + o[:, 0].view(1, k, 1, 1, 1) * a_n.unsqueeze(1)
             + o[:, 1].view(1, k, 1, 1, 1) * b_n.unsqueeze(1))
        return g.expand(B, k, H, W, 2).reshape(B, k * H, W, 2)
    return grid_of


def _offsets(n_a: int, n_b: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(D, 2)`` integer offsets ``(a, b)`` for ``a in [-n_a, n_a]`` (major) and ``b in [-n_b, n_b]``."""
    a = torch.arange(-n_a, n_a + 1, dtype=dtype, device=device)
    b = torch.arange(-n_b, n_b + 1, dtype=dtype, device=device)
    aa, bb = torch.meshgrid(a, b, indexing="ij")
    return torch.stack([aa.reshape(-1), bb.reshape(-1)], -1)


def _autocast_volume(dev: str, fn: Callable[..., torch.Tensor], features: Tuple[torch.Tensor, ...],
                     geometry: Tuple[torch.Tensor, ...], *rest: Any) -> torch.Tensor:
    """A cost volume under autocast: positions and sampling in float32 (float64 if any input is), autocast off;
    the costs are returned in the autocast dtype (float64 stays float64)."""
    dt = geometry_dtype(features + geometry)
    with no_autocast(dev):
        cost = fn(*(f.to(dt) for f in features), *(g.to(dt) for g in geometry), *rest)
    return cost if dt == torch.float64 else cost.to(torch.get_autocast_dtype(dev))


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
                          chunk: Optional[int] = None) -> torch.Tensor:
    """Correlation of source features with target features sampled at arbitrary target positions.

    Args:
        f_src: ``(B, C, H, W)`` source features.
        f_tgt: ``(B, C, Ht, Wt)`` target features.
        grid: ``(B, D, H, W, 2)`` target pixel positions ``(u, v)`` (pixel centres at integers) per source pixel.
        chunk: grid positions sampled at once (memory ``O(B C chunk H W)``; same result); None picks
            :func:`default_chunk`.

    Returns:
        ``(B, D, H, W)`` costs ``f_src(x)^T f_tgt(p) / C``; positions outside the target read zeros. Under
        ``torch.autocast`` see :func:`epipolar_cost_volume` for the dtypes.
    """
    dev = autocast_device((f_src, f_tgt, grid))
    if dev is not None:
        return _autocast_volume(dev, cost_volume_from_grid, (f_src, f_tgt), (grid,), chunk)
    B, C, H, W = _check_features(f_src, f_tgt)
    sg = check_tensor(grid, "grid", ("B", "D", "H", "W", 2))
    if (sg["B"], sg["H"], sg["W"]) != (B, H, W):
        raise ValueError(f"grid must have shape (B, D, H, W, 2) = ({B}, D, {H}, {W}, 2), got {tuple(grid.shape)}")
    if chunk is None:
        chunk = default_chunk(sg["D"], C)
    check_positive_int(chunk, "chunk", allow_zero=False)
    return cast(torch.Tensor, _GridCostVolume.apply(f_src, f_tgt, grid.to(f_src.dtype), chunk))


def epipolar_cost_volume(f_src: torch.Tensor, f_tgt: torch.Tensor, flow: torch.Tensor, F: torch.Tensor,
                         h_max: int, v_max: int, chunk: Optional[int] = None) -> torch.Tensor:
    """Cost volume on the epipolar-aligned grid around the regularised flow (the paper's).

    Args:
        f_src: ``(B, C, H, W)`` source features.
        f_tgt: ``(B, C, H, W)`` target features at the same level.
        flow: ``(B, 2, H, W)`` (upsampled) flow in this level's pixels.
        F: ``(B, 3, 3)`` fundamental matrices for this level's pixels (a batch of 1 broadcasts).
        h_max: half range along the epipolar line.
        v_max: half range across it.
        chunk: grid positions sampled at once (speed/memory trade-off only; None = :func:`default_chunk`).

    Returns:
        ``(B, (2 h_max + 1)(2 v_max + 1), H, W)``, sample order as :func:`fmgeo.epipolar_grid` (h-major).

    Mixed precision: under ``torch.autocast`` the features may come in the compute dtype (bf16 / fp16) and the
    geometry in float32; the regularisation, the directions and the sampling positions are computed in float32
    (float64 when any input is float64) with autocast off, and the features are read and correlated in that
    dtype too (``grid_sample`` needs the features in the grid's dtype, and a bf16 position is off by up to
    0.3 px 80 px from the centre). The costs are returned in the autocast compute dtype, ready for the next
    convolution and at half the memory. Outside autocast all inputs must share one dtype (``ValueError``).

    Example:
        >>> f = torch.randn(1, 16, 8, 10)
        >>> K = torch.tensor([[[10., 0., 4.5], [0., 10., 3.5], [0., 0., 1.]]])
        >>> F = fundamental_from_pose(K, K, torch.eye(3)[None], torch.tensor([[1., 0., 0.]]))
        >>> epipolar_cost_volume(f, f, torch.zeros(1, 2, 8, 10), F, 3, 1).shape
        torch.Size([1, 21, 8, 10])
    """
    dev = autocast_device((f_src, f_tgt, flow, F))
    if dev is not None:
        return _autocast_volume(dev, epipolar_cost_volume, (f_src, f_tgt), (flow, F), h_max, v_max, chunk)
    B, C, H, W = _check_features(f_src, f_tgt)
    sf = check_tensor(flow, "flow", ("B", 2, "H", "W"))
    if (sf["B"], sf["H"], sf["W"]) != (B, H, W):
        raise ValueError(f"flow must have shape ({B}, 2, {H}, {W}) like f_src, got {tuple(flow.shape)}")
    check_tensor(F, "F", ("B", 3, 3))
    check_positive_int(h_max, "h_max")
    check_positive_int(v_max, "v_max")
    w_r = regularize_flow(flow, F)
    d_par, d_perp = epipolar_directions(F, H, W)
    center = pixel_grid(H, W, device=flow.device, dtype=flow.dtype) + w_r
    offsets = _offsets(h_max, v_max, f_src.dtype, f_src.device)  # (h, v), h-major as epipolar_grid
    return _lattice_volume(f_src, f_tgt, center, d_par, d_perp, offsets, chunk)


def _lattice_volume(f_src: torch.Tensor, f_tgt: torch.Tensor, center: torch.Tensor, d_a: torch.Tensor,
                    d_b: torch.Tensor, offsets: torch.Tensor, chunk: Optional[int]) -> torch.Tensor:
    B, C = f_src.shape[:2]
    if chunk is None:
        chunk = default_chunk(offsets.shape[0], C)
    check_positive_int(chunk, "chunk", allow_zero=False)
    shape = (B,) + tuple(center.shape[1:])
    dt = f_src.dtype
    if torch.jit.is_tracing():  # ONNX export: plain ops instead of the custom autograd node, sizes baked in
        Ht, Wt = (int(n) for n in f_tgt.shape[-2:])
        grid_of = _lattice(center.to(dt).expand(shape), d_a.to(dt).expand(shape), d_b.to(dt).expand(shape), offsets,
                           Ht, Wt)
        return _forward_chunks(f_src, f_tgt, int(offsets.shape[0]), int(offsets.shape[0]), grid_of)  # one chunk
    # the directions stay broadcastable (constant axes of a window: (1, 2, 1, 1)), see _lattice
    return cast(torch.Tensor, _LatticeCostVolume.apply(f_src, f_tgt, center.to(dt).expand(shape), d_a.to(dt),
                                                       d_b.to(dt), offsets, chunk))


@autocast_geometry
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
                       chunk: Optional[int] = None) -> torch.Tensor:
    """PWC-Net's square-window cost volume around ``x + w`` (the ablation; levels without a pose).

    Args:
        f_src: ``(B, C, H, W)`` source features.
        f_tgt: ``(B, C, H, W)`` target features.
        flow: ``(B, 2, H, W)`` (upsampled) flow in this level's pixels (zeros for the coarsest level).
        radius: half window size ``r``.
        chunk: grid positions sampled at once (None = :func:`default_chunk`).

    Returns:
        ``(B, (2r+1)^2, H, W)``, order ``k = (dy + r)(2r + 1) + (dx + r)``. Under ``torch.autocast`` see
        :func:`epipolar_cost_volume` for the dtypes.
    """
    dev = autocast_device((f_src, f_tgt, flow))
    if dev is not None:
        return _autocast_volume(dev, window_cost_volume, (f_src, f_tgt), (flow,), radius, chunk)
    B, C, H, W = _check_features(f_src, f_tgt)
    sf = check_tensor(flow, "flow", ("B", 2, "H", "W"))
    if (sf["B"], sf["H"], sf["W"]) != (B, H, W):
        raise ValueError(f"flow must have shape ({B}, 2, {H}, {W}) like f_src, got {tuple(flow.shape)}")
    check_positive_int(radius, "radius")
    center = pixel_grid(H, W, device=flow.device, dtype=flow.dtype) + flow
    ex = torch.zeros(1, 2, 1, 1, dtype=f_src.dtype, device=f_src.device)
    ey = ex.clone()
    ex[:, 0], ey[:, 1] = 1.0, 1.0
    offsets = _offsets(radius, radius, f_src.dtype, f_src.device)  # (dy, dx), dy-major as window_grid
    return _lattice_volume(f_src, f_tgt, center, ey, ex, offsets, chunk)
