"""The sample dict every fmnet dataset yields, and its construction from posed views.

Keys (docs/architecture.md): ``source (3,H,W)``, ``targets (N,3,H,W)``, ``K (3,3)``, ``T_tgt_src (N,4,4)``,
``depth (1,H,W)`` (zeros if unknown), ``flow (N,2,H,W)`` and ``flow_valid (N,1,H,W)`` (zeros if unknown),
``view_valid (N,) bool``, ``has_depth``, ``has_flow``, ``has_pose`` (bools), ``name`` (str). Tensors are float32,
images RGB in [0, 1]. ``N = num_views - 1``: ``num_views`` counts all views, the source included.
"""

from __future__ import annotations

from typing import Dict, Optional

import torch

import fmgeo
from fmnet.data.ground_truth import flow_from_depth

__all__ = ["SAMPLE_KEYS", "make_sample", "sample_from_views", "check_rotation", "check_depth", "check_sample"]

SAMPLE_KEYS = ("source", "targets", "K", "T_tgt_src", "depth", "flow", "flow_valid", "view_valid",
               "has_depth", "has_flow", "has_pose", "name")


def check_rotation(R: torch.Tensor, name: str = "R", tol: float = 1e-3) -> None:
    """Raise ValueError unless every ``R (..., 3, 3)`` is a rotation: ``R^T R = I`` and ``det R = 1`` within tol.

    Args:
        R: rotation matrices.
        name: the argument name used in the message.
        tol: allowed max-abs deviation of ``R^T R`` from ``I`` and of ``det R`` from 1.
    """
    if not torch.isfinite(R).all():
        raise ValueError(f"{name} has non-finite values")
    R = R.to(torch.float64)
    eye = torch.eye(3, dtype=R.dtype)
    orth = (R.transpose(-1, -2) @ R - eye).abs().amax().item()
    det = (torch.linalg.det(R) - 1).abs().amax().item()
    if orth > tol or det > tol:
        raise ValueError(f"{name} is not a rotation: max |R^T R - I| = {orth:.3g}, max |det R - 1| = {det:.3g} "
                         f"(tolerance {tol:g})")


def check_depth(depth: torch.Tensor, name: str = "depth") -> None:
    """Raise ValueError if a depth map holds NaN/inf or negative values (0 = invalid is allowed)."""
    bad = ~torch.isfinite(depth)
    if bad.any():
        raise ValueError(f"{name} has {int(bad.sum())} non-finite values (use 0 for invalid depth)")
    if (depth < 0).any():
        raise ValueError(f"{name} has {int((depth < 0).sum())} negative values (min {float(depth.min()):.3g})")


def make_sample(source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor, T_tgt_src: Optional[torch.Tensor],
                name: str, depth: Optional[torch.Tensor] = None, flow: Optional[torch.Tensor] = None,
                flow_valid: Optional[torch.Tensor] = None,
                view_valid: Optional[torch.Tensor] = None) -> Dict[str, object]:
    """Assemble a sample dict with the contract's keys, dtypes and zero fillers.

    Args:
        source: (3, H, W) RGB in [0, 1].
        targets: (N, 3, H, W).
        K: (3, 3) intrinsics of these pixels.
        T_tgt_src: (N, 4, 4) or None (unknown: identity is stored and ``has_pose`` False).
        name: sample name.
        depth: optional (1, H, W) source z-depth (0 = invalid).
        flow, flow_valid: optional (N, 2, H, W) and (N, 1, H, W).
        view_valid: optional (N,) bool (default all True).

    Returns:
        The sample dict.
    """
    _, h, w = source.shape
    n = targets.shape[0]
    f32 = torch.float32
    return {
        "source": source.to(f32).contiguous(),
        "targets": targets.to(f32).contiguous(),
        "K": K.to(f32),
        "T_tgt_src": (torch.eye(4).expand(n, 4, 4).clone() if T_tgt_src is None else T_tgt_src.to(f32)),
        "depth": torch.zeros(1, h, w) if depth is None else depth.to(f32),
        "flow": torch.zeros(n, 2, h, w) if flow is None else flow.to(f32),
        "flow_valid": torch.zeros(n, 1, h, w) if flow_valid is None else flow_valid.to(f32),
        "view_valid": torch.ones(n, dtype=torch.bool) if view_valid is None else view_valid.to(torch.bool),
        "has_depth": depth is not None,
        "has_flow": flow is not None,
        "has_pose": T_tgt_src is not None,
        "name": str(name),
    }


def sample_from_views(images: torch.Tensor, K: torch.Tensor, cam2world: Optional[torch.Tensor], name: str,
                      depths: Optional[torch.Tensor] = None, with_flow: bool = True,
                      occlusion_tolerance: float = 0.01) -> Dict[str, object]:
    """Sample from V posed views, view 0 being the source.

    ``T_tgt_src = inv(T_world_tgt) @ T_world_src`` (:func:`fmgeo.relative_pose`). When the source depth is known
    and ``with_flow``, the flow is :func:`~fmnet.data.ground_truth.flow_from_depth`, with the occlusion test when
    the target depths are known too (without target depth only the view test is applied, so occluded pixels may
    be marked valid; loaders without target depth therefore pass ``with_flow=False``).

    Args:
        images: (V, 3, H, W) RGB in [0, 1].
        K: (3, 3) intrinsics.
        cam2world: (V, 4, 4) camera-to-world poses, or None when unknown.
        name: sample name.
        depths: optional (V, 1, H, W) z-depths (0 = invalid); rows of zeros mean unknown for that view.
        with_flow: compute GT flow from depth and pose.
        occlusion_tolerance: relative tolerance of the occlusion test.

    Returns:
        The sample dict with ``N = V - 1`` targets.
    """
    v = images.shape[0]
    if v < 2:
        raise ValueError(f"images must hold at least 2 views (source + 1 target), got {v}")
    T = None
    if cam2world is not None:
        c2w = cam2world.to(torch.float64)
        T = fmgeo.relative_pose(c2w[:1].expand(v - 1, 4, 4), c2w[1:])
    depth = None if depths is None else depths[0]
    flow = valid = None
    if with_flow and depth is not None and T is not None:
        tgt_known = depths[1:].flatten(1).gt(0).any(1)
        # float64: near the epipole float32 flow drifts off the epipolar line by up to ~0.03 px
        K64 = K.to(torch.float64)[None].expand(v - 1, 3, 3)
        d_src = depth.to(torch.float64)[None].expand(v - 1, 1, *depth.shape[-2:])
        flow, valid = flow_from_depth(d_src, K64, T, depths[1:].to(torch.float64), rel_tol=occlusion_tolerance)
        if not bool(tgt_known.all()):
            f2, v2 = flow_from_depth(d_src, K64, T, None)
            sel = tgt_known[:, None, None, None]
            flow, valid = torch.where(sel, flow, f2), torch.where(sel, valid, v2)
    return make_sample(images[0], images[1:], K, T, name, depth=depth, flow=flow, flow_valid=valid)


def check_sample(sample: Dict[str, object]) -> None:
    """Raise ValueError unless ``sample`` follows the contract (keys, shapes, dtypes, value ranges)."""
    missing = [k for k in SAMPLE_KEYS if k not in sample]
    if missing:
        raise ValueError(f"sample is missing keys {missing}")
    src, tgt = sample["source"], sample["targets"]
    if src.dim() != 3 or src.shape[0] != 3:
        raise ValueError(f"source must be (3, H, W), got {tuple(src.shape)}")
    _, h, w = src.shape
    n = tgt.shape[0]
    shapes = {"targets": (n, 3, h, w), "K": (3, 3), "T_tgt_src": (n, 4, 4), "depth": (1, h, w),
              "flow": (n, 2, h, w), "flow_valid": (n, 1, h, w), "view_valid": (n,)}
    for key, shape in shapes.items():
        if tuple(sample[key].shape) != shape:
            raise ValueError(f"{key} must have shape {shape}, got {tuple(sample[key].shape)}")
        want = torch.bool if key == "view_valid" else torch.float32
        if sample[key].dtype != want:
            raise ValueError(f"{key} must be {want}, got {sample[key].dtype}")
    for key in ("source", "targets"):
        x = sample[key]
        if not torch.isfinite(x).all() or x.min() < 0 or x.max() > 1:
            raise ValueError(f"{key} must hold finite values in [0, 1] (range {float(x.min()):.3g}.."
                             f"{float(x.max()):.3g})")
    check_depth(sample["depth"])
    if sample["has_pose"]:
        check_rotation(sample["T_tgt_src"][:, :3, :3], "T_tgt_src rotation")
