"""Ground-truth flow of a static scene from depth and pose, with validity from a view test and a depth test."""

from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F

import fmgeo

__all__ = ["flow_from_depth"]


def flow_from_depth(depth: torch.Tensor, K: torch.Tensor, T_tgt_src: torch.Tensor,
                    depth_tgt: Optional[torch.Tensor] = None,
                    rel_tol: float = 0.01) -> Tuple[torch.Tensor, torch.Tensor]:
    """Rigid flow source -> target and where it is valid.

    The flow is :func:`fmgeo.rigid_flow`. A pixel is valid when its source depth is > 0, its point lies in front of
    the target camera, it lands inside the target image (``0 <= u <= W - 1``, ``0 <= v <= H - 1``) and, when the
    target depth is given, it is not occluded: the target depth read bilinearly at the landing point (all four
    neighbours valid) agrees with the point's target-camera z within ``rel_tol`` (relative).

    Args:
        depth: (B, 1, H, W) source z-depth, 0 = invalid.
        K: (B, 3, 3) intrinsics (same camera for source and target; a batch of 1 broadcasts).
        T_tgt_src: (B, 4, 4) pose with ``X_t = R X_s + t``.
        depth_tgt: optional (B, 1, H, W) target z-depth for the occlusion test (0 = unknown, counts as occluded).
        rel_tol: relative depth tolerance of the occlusion test.

    Returns:
        flow (B, 2, H, W) in pixels (0 where invalid) and valid (B, 1, H, W) bool.

    Raises:
        ValueError: on wrong shapes, non-finite values or a non-positive ``rel_tol``.
    """
    if not isinstance(depth, torch.Tensor) or depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be a (B, 1, H, W) tensor, got {getattr(depth, 'shape', type(depth))}")
    b, _, h, w = depth.shape
    if not torch.isfinite(depth).all():
        raise ValueError("depth has non-finite values")
    if not isinstance(T_tgt_src, torch.Tensor) or T_tgt_src.shape != (b, 4, 4):
        raise ValueError(f"T_tgt_src must have shape ({b}, 4, 4), got {getattr(T_tgt_src, 'shape', None)}")
    if depth_tgt is not None and (not isinstance(depth_tgt, torch.Tensor) or depth_tgt.shape != depth.shape):
        raise ValueError(f"depth_tgt must have the shape of depth {tuple(depth.shape)}, "
                         f"got {getattr(depth_tgt, 'shape', None)}")
    if rel_tol <= 0:
        raise ValueError(f"rel_tol must be > 0, got {rel_tol}")
    fmgeo.check_intrinsics(K, "K", batched=True)
    R, t = fmgeo.rt_from_pose(T_tgt_src)
    flow, valid = fmgeo.rigid_flow(depth, K, R, t, return_valid=True)
    pts = fmgeo.unproject_depth(depth, K)  # (B, 3, H, W)
    z_t = torch.einsum("bj,bjhw->bhw", R[:, 2], pts)[:, None] + t[:, 2, None, None, None]
    grid = fmgeo.pixel_grid(h, w, device=depth.device, dtype=depth.dtype) + flow
    u, v = grid[:, 0:1], grid[:, 1:2]
    valid = valid & (depth > 0) & (z_t > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    if depth_tgt is not None:
        norm = torch.cat([2 * u / max(w - 1, 1) - 1, 2 * v / max(h - 1, 1) - 1], 1).permute(0, 2, 3, 1)
        known = (depth_tgt > 0).to(depth.dtype)
        d_t = F.grid_sample(depth_tgt, norm, mode="bilinear", padding_mode="border", align_corners=True)
        k_t = F.grid_sample(known, norm, mode="bilinear", padding_mode="border", align_corners=True)
        valid = valid & (k_t > 0.999) & ((z_t - d_t).abs() <= rel_tol * d_t)
    flow = torch.where(valid, flow, torch.zeros_like(flow))
    return flow, valid
