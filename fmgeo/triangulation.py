"""Two-view triangulation: the triangulation layer, direct per-pixel depth, and rigid flow.

For a source pixel ``x`` with z-depth ``d`` and flow ``w``: ``x + w = pi(K R K^-1 [x, 1] d + K t)`` with
``pi([a, b, c]) = (a / c, b / c)``, for ``T_tgt_src`` (``X_t = R X_s + t``) and the same ``K`` for both views.
"""

from __future__ import annotations

from typing import Literal, Tuple, Union, overload

import math

import torch

from ._amp import autocast_geometry
from ._ops import cross, vector_norm
from ._checks import check_batch, check_intrinsics, check_same_dtype, check_tensor
from .camera import _homogeneous_grid, pixel_grid

__all__ = ["triangulation_layer", "triangulate_depth", "rigid_flow"]


def _check_motion(flow_or_depth: torch.Tensor, name: str, channels: int, K: torch.Tensor, R: torch.Tensor,
                  t: torch.Tensor) -> Tuple[int, int, int]:
    s = check_tensor(flow_or_depth, name, ("B", channels, "H", "W"))
    check_intrinsics(K, "K")
    sR = check_tensor(R, "R", ("B", 3, 3))
    st = check_tensor(t, "t", ("B", 3))
    B = check_batch({name: s["B"], "K": K.shape[0], "R": sR["B"], "t": st["B"]})
    check_same_dtype({name: flow_or_depth, "K": K, "R": R, "t": t})
    return B, s["H"], s["W"]


def _rotated_rays_and_kt(K: torch.Tensor, R: torch.Tensor, t: torch.Tensor, H: int, W: int,
                         B: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """``a = K R K^-1 [x, 1]`` ``(B, 3, H, W)`` and ``b = K t`` ``(B, 3, 1, 1)``."""
    hom = _homogeneous_grid(H, W, K).flatten(2)  # (1, 3, HW)
    M = K @ R @ torch.linalg.inv(K)
    a = (M @ hom).reshape(-1, 3, H, W).expand(B, 3, H, W)
    b = (K @ t.unsqueeze(-1)).reshape(-1, 3, 1, 1).expand(B, 3, 1, 1)
    return a, b


@autocast_geometry
def triangulation_layer(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The paper's triangulation layer: ``[x + w (2), K R K^-1 [x, 1] (3), K t (3)]`` per pixel.

    With the true depth ``d`` these satisfy ``(x + w) (a_3 d + b_3) = a_{1,2} d + b_{1,2}`` where ``a`` are
    channels 2-4 and ``b`` channels 5-7. No normalisation is applied (the network normalises).

    Args:
        flow: ``(B, 2, H, W)`` flow source -> target in pixels.
        K: ``(B, 3, 3)`` intrinsics of these pixels (a batch of 1 broadcasts).
        R: ``(B, 3, 3)`` rotation of ``T_tgt_src``.
        t: ``(B, 3)`` translation of ``T_tgt_src``.

    Returns:
        ``(B, 8, H, W)``.
    """
    B, H, W = _check_motion(flow, "flow", 2, K, R, t)
    a, b = _rotated_rays_and_kt(K, R, t, H, W, B)
    x = pixel_grid(H, W, device=flow.device, dtype=flow.dtype)
    return torch.cat([x + flow, a, b.expand(B, 3, H, W)], dim=1)


_Pair = Tuple[torch.Tensor, torch.Tensor]
_Triple = Tuple[torch.Tensor, torch.Tensor, torch.Tensor]


@overload
def triangulate_depth(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                      min_parallax_deg: float = 0.5, return_parallax: Literal[False] = False) -> _Pair: ...


@overload
def triangulate_depth(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                      min_parallax_deg: float = 0.5, *, return_parallax: Literal[True]) -> _Triple: ...


@overload
def triangulate_depth(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                      min_parallax_deg: float, return_parallax: Literal[True]) -> _Triple: ...


@overload
def triangulate_depth(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                      min_parallax_deg: float = 0.5, return_parallax: bool = False) -> Union[_Pair, _Triple]: ...


@autocast_geometry
def triangulate_depth(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                      min_parallax_deg: float = 0.5, return_parallax: bool = False) -> Union[_Pair, _Triple]:
    """Direct per-pixel triangulation of source z-depth from flow and relative pose.

    Solves ``(x + w) (a_3 d + b_3) = a_{1,2} d + b_{1,2}`` (``a = K R K^-1 [x, 1]``, ``b = K t``) for ``d`` in the
    least-squares sense. A pixel is invalid (depth 0, valid False) when the result is not finite, when it lies
    behind either camera (``d <= 0`` or target depth ``<= 0``), or when the parallax angle between the two viewing
    rays of the triangulated point is below ``min_parallax_deg`` (near the epipole, pure rotation, ``t = 0``:
    ill-conditioned). Depth is in the units of ``t``.

    Args:
        flow: ``(B, 2, H, W)`` flow source -> target in pixels.
        K: ``(B, 3, 3)`` intrinsics (a batch of 1 broadcasts).
        R: ``(B, 3, 3)`` rotation of ``T_tgt_src``.
        t: ``(B, 3)`` translation of ``T_tgt_src``.
        min_parallax_deg: minimum parallax angle (degrees) for a valid pixel.
        return_parallax: also return the ``(B, 1, H, W)`` parallax angle in degrees (0 where not finite).

    Returns:
        ``depth (B, 1, H, W)`` and ``valid (B, 1, H, W)`` bool (and ``parallax`` when ``return_parallax``).
    """
    B, H, W = _check_motion(flow, "flow", 2, K, R, t)
    if not isinstance(min_parallax_deg, (int, float)) or not 0 <= min_parallax_deg < 90:
        raise ValueError(f"min_parallax_deg must be in [0, 90), got {min_parallax_deg!r}")
    a, b = _rotated_rays_and_kt(K, R, t, H, W, B)
    p = pixel_grid(H, W, device=flow.device, dtype=flow.dtype) + flow
    c = torch.cat([p[:, 0:1] * a[:, 2:3] - a[:, 0:1], p[:, 1:2] * a[:, 2:3] - a[:, 1:2]], 1)
    r = torch.cat([b[:, 0:1] - p[:, 0:1] * b[:, 2:3], b[:, 1:2] - p[:, 1:2] * b[:, 2:3]], 1)
    cc = (c * c).sum(1, keepdim=True)
    ok = cc > 0
    d = (c * r).sum(1, keepdim=True) / torch.where(ok, cc, torch.ones_like(cc))
    # Parallax: angle at the point between the source ray X and the target ray X - C_t (C_t = -R^T t).
    rays = torch.linalg.inv(K) @ _homogeneous_grid(H, W, K).flatten(2)
    X = d * rays.reshape(-1, 3, H, W)
    C_t = -(R.transpose(-2, -1) @ t.unsqueeze(-1)).reshape(-1, 3, 1, 1)
    Y = X - C_t
    sin = vector_norm(cross(X, Y, dim=1), dim=1, keepdim=True)
    cos = (X * Y).sum(1, keepdim=True)
    parallax = torch.atan2(sin, cos) * (180.0 / math.pi)  # (rad2deg has no ONNX op)
    z_t = a[:, 2:3] * d + b[:, 2:3]
    valid = ok & torch.isfinite(d) & (d > 0) & (z_t > 0) & torch.isfinite(parallax) & (parallax >= min_parallax_deg)
    if min_parallax_deg == 0:
        valid = valid & (parallax > 0)
    depth = torch.where(valid, d, torch.zeros_like(d))
    if return_parallax:
        return depth, valid, torch.where(torch.isfinite(parallax), parallax, torch.zeros_like(parallax))
    return depth, valid


@overload
def rigid_flow(depth: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
               return_valid: Literal[False] = False) -> torch.Tensor: ...


@overload
def rigid_flow(depth: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
               return_valid: Literal[True]) -> _Pair: ...


@overload
def rigid_flow(depth: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
               return_valid: bool = False) -> Union[torch.Tensor, _Pair]: ...


@autocast_geometry
def rigid_flow(depth: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
               return_valid: bool = False) -> Union[torch.Tensor, _Pair]:
    """Flow induced by a static scene with source depth ``depth`` and camera motion ``T_tgt_src``.

    ``w(x) = pi(K (R d K^-1 [x, 1] + t)) - x``. Pixels with ``depth <= 0`` (invalid) or whose point lands at or
    behind the target camera get flow 0 (and valid False).

    Args:
        depth: ``(B, 1, H, W)`` source z-depth in the units of ``t``; 0 = invalid.
        K: ``(B, 3, 3)`` intrinsics (a batch of 1 broadcasts).
        R: ``(B, 3, 3)`` rotation of ``T_tgt_src``.
        t: ``(B, 3)`` translation of ``T_tgt_src``.
        return_valid: also return the ``(B, 1, H, W)`` bool mask of valid pixels.

    Returns:
        ``flow (B, 2, H, W)``, and ``valid (B, 1, H, W)`` when ``return_valid``.
    """
    B, H, W = _check_motion(depth, "depth", 1, K, R, t)
    a, b = _rotated_rays_and_kt(K, R, t, H, W, B)
    q = a * depth + b
    z = q[:, 2:3]
    valid = (depth > 0) & (z > 1e-9 * depth.abs().clamp_min(1.0))
    z_safe = torch.where(valid, z, torch.ones_like(z))
    x = pixel_grid(H, W, device=depth.device, dtype=depth.dtype)
    flow = torch.where(valid, q[:, :2] / z_safe - x, torch.zeros_like(q[:, :2]))
    return (flow, valid) if return_valid else flow


