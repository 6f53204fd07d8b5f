"""The loss of each training stage and the cheap per-step metrics logged with it.

Stages (the paper's schedule):

- ``flow``: flow loss (levels 5..1) + motion loss (pose levels); the depth network is not run.
- ``depth`` / ``fusion``: scale-invariant berHu depth loss + depth-gradient loss (levels 3..1) with the
  flow-motion network frozen; ``fusion`` on groups of views.
- ``joint``: all four losses, everything trained.

Ground-truth depth is divided by the norm of the first valid target's ground-truth translation, the unit the
network's depth is returned in (docs/architecture.md); the scale-invariant losses do not depend on it, the logged
depth values do.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as nnf

from fmgeo import (depth_gradient_loss, edge_aware_smoothness_loss, flow_loss, matrix_to_axis_angle, motion_loss,
                   photometric_loss, rigid_flow, rotation_error_deg, scale_invariant_depth_loss,
                   translation_error_deg, axis_angle_to_matrix, warp_by_flow)
from fmnet.train.config import OptimSection

__all__ = ["FLOW_STAGES", "DEPTH_STAGES", "normalized_depth", "self_supervised_terms", "stage_loss", "step_metrics"]

FLOW_STAGES = ("flow", "joint")
DEPTH_STAGES = ("depth", "fusion", "joint")


def normalized_depth(depth: torch.Tensor, T_gt: torch.Tensor, view_mask: torch.Tensor,
                     has_pose: torch.Tensor) -> torch.Tensor:
    """Ground-truth depth in units of the first valid target's translation norm.

    Args:
        depth: ``(B, 1, H, W)`` depth (0 = invalid).
        T_gt: ``(B, N, 4, 4)`` ground-truth ``T_tgt_src``.
        view_mask: ``(B, N)`` bool, which targets exist.
        has_pose: ``(B,)`` bool; samples without a pose keep their depth.

    Returns:
        ``(B, 1, H, W)`` depth; samples whose reference translation is zero keep their depth.
    """
    norms = T_gt[..., :3, 3].norm(dim=-1)  # (B, N)
    first = torch.argmax(view_mask.to(torch.int64), dim=1)
    ref = norms.gather(1, first[:, None]).squeeze(1)
    ok = has_pose & view_mask.any(dim=1) & (ref > 1e-9)
    scale = torch.where(ok, ref, torch.ones_like(ref))
    return depth / scale.to(depth)[:, None, None, None]


def _full_res_flow(flow: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``(B, N, 2, h, w)`` level flow -> ``(B * N, 2, H, W)`` in full-resolution pixels."""
    b, n, _, h, w = flow.shape
    up = nnf.interpolate(flow.reshape(b * n, 2, h, w).float(), size=(H, W), mode="bilinear", align_corners=False)
    return up * torch.tensor([W / w, H / h], device=up.device, dtype=up.dtype).view(1, 2, 1, 1)


def self_supervised_terms(out: dict[str, Any], prep: dict[str, Any], stage: str, optim: OptimSection
                          ) -> dict[str, torch.Tensor]:
    """Photometric (SSIM + L1) and edge-aware smoothness terms over all pixels (monodepth2), weighted.

    Each target is warped into the source and compared with it where the warp lands inside the target image.
    In the flow stages the warp is the network's final flow (its smoothness: the flow divided by the image width);
    in the depth stages it is the rigid flow of the predicted depth and the sample's pose ``T_gt`` (the teacher's
    pose for ``teacher`` samples, the true one for generated scenes), its translation in the depth's unit (the
    norm of the first valid target's translation), and the smoothness is that of the mean-normalised disparity.

    Returns:
        dict with ``photometric`` and/or ``smoothness`` (only the terms with a weight > 0).
    """
    src, tgts, vm = prep["source"].float(), prep["targets"].float(), prep["view_mask"]
    b, n = tgts.shape[:2]
    H, W = src.shape[-2:]
    src_n = src[:, None].expand(b, n, 3, H, W).reshape(b * n, 3, H, W)
    tgt_n = tgts.reshape(b * n, 3, H, W)
    keep = vm.reshape(b * n, 1, 1, 1).to(src)
    photo, smooth = [], []
    content = prep.get("target_content")  # (B, N, 1, H, W): where a derotated target shows its own view
    content = None if content is None else content.reshape(b * n, 1, H, W).to(src)

    def seen(inside: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
        if content is None:
            return inside
        return inside * (warp_by_flow(content, flow)[0] > 0.999).to(src)

    if stage in FLOW_STAGES:
        flow = _full_res_flow(out["flows"][-1], H, W)
        warped, inside = warp_by_flow(tgt_n, flow)
        photo.append(photometric_loss(warped, src_n, seen(inside, flow) * keep))
        smooth.append(edge_aware_smoothness_loss(flow / W, src_n, normalize=False))
    if stage in DEPTH_STAGES and "depth" in out:
        depth = out["depth"].float()
        T = prep["T_gt"].float()
        norms = T[..., :3, 3].norm(dim=-1)
        first = torch.argmax(vm.to(torch.int64), dim=1)
        ref = norms.gather(1, first[:, None]).clamp_min(1e-9)  # (B, 1)
        R, t = T[..., :3, :3].reshape(b * n, 3, 3), (T[..., :3, 3] / ref[..., None]).reshape(b * n, 3)
        d_n = depth[:, None].expand(b, n, 1, H, W).reshape(b * n, 1, H, W)
        K_n = prep["K"].float()[:, None].expand(b, n, 3, 3).reshape(b * n, 3, 3)
        flow, ok = rigid_flow(d_n, K_n, R, t, return_valid=True)
        warped, inside = warp_by_flow(tgt_n, flow)
        inside = seen(inside, flow)
        pose_ok = prep["has_pose"][:, None].expand(b, n).reshape(b * n, 1, 1, 1).to(src)
        photo.append(photometric_loss(warped, src_n, inside * ok.to(src) * keep * pose_ok))
        smooth.append(edge_aware_smoothness_loss(1.0 / depth.clamp_min(1e-6), src, normalize=True))
    terms: dict[str, torch.Tensor] = {}
    if optim.photometric_weight > 0 and photo:
        terms["photometric"] = optim.photometric_weight * sum(photo)
    if optim.smoothness_weight > 0 and smooth:
        terms["smoothness"] = optim.smoothness_weight * sum(smooth)
    return terms


def stage_loss(out: dict[str, Any], prep: dict[str, Any], stage: str, optim: OptimSection
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss of one step and its weighted terms.

    Args:
        out: ``FMD.forward`` output.
        prep: ``prepare_batch`` output.
        stage: ``flow``, ``depth``, ``fusion`` or ``joint``.
        optim: loss weights.

    Returns:
        ``(loss, terms)`` with ``terms`` the float values of ``flow``, ``motion``, ``depth``, ``gradient`` (the
        ones the stage uses), and ``photometric`` / ``smoothness`` when their weights are > 0
        (:func:`self_supervised_terms`).
    """
    terms: dict[str, torch.Tensor] = {}
    vm = prep["view_mask"]
    if stage in FLOW_STAGES:
        valid = prep["flow_valid"] * prep["has_flow"][:, None, None, None, None].to(prep["flow_valid"])
        terms["flow"] = optim.flow_weight * flow_loss(out["flows"], prep["flow"], valid)
        R_gt, t_gt = prep["T_gt"][..., :3, :3], prep["T_gt"][..., :3, 3]
        r_gt = matrix_to_axis_angle(R_gt)
        mask = vm & prep["has_pose"][:, None]
        terms["motion"] = optim.motion_weight * motion_loss(out["rotations"], out["translations"], r_gt, t_gt,
                                                            mask=mask)
    if stage in DEPTH_STAGES:
        gt = normalized_depth(prep["depth"], prep["T_gt"], vm, prep["has_pose"])
        mask = (prep["has_depth"][:, None, None, None] & (gt > 0)).expand_as(gt)
        terms["depth"] = optim.depth_weight * scale_invariant_depth_loss(out["log_depths"], gt, mask)
        terms["gradient"] = optim.gradient_weight * depth_gradient_loss(out["log_depths"], gt, mask)
    if optim.photometric_weight > 0 or optim.smoothness_weight > 0:
        terms.update(self_supervised_terms(out, prep, stage, optim))
    loss = sum(terms.values())
    return loss, {k: float(v.detach()) for k, v in terms.items()}


@torch.no_grad()
def step_metrics(out: dict[str, Any], prep: dict[str, Any]) -> dict[str, float]:
    """Cheap training-batch metrics: final-level flow EPE (full-resolution pixels) and pose errors (degrees).

    Returns:
        dict with ``epe``, ``rot_deg``, ``trans_deg`` (means over valid targets; missing when undefined).
    """
    res: dict[str, float] = {}
    vm = prep["view_mask"]
    flow = out["flows"][-1]
    b, n = flow.shape[:2]
    H, W = prep["flow"].shape[-2:]
    up = nnf.interpolate(flow.reshape(b * n, 2, *flow.shape[-2:]).float(), size=(H, W), mode="bilinear",
                         align_corners=False)
    up = up * torch.tensor([W / flow.shape[-1], H / flow.shape[-2]], device=up.device).view(1, 2, 1, 1)
    valid = (prep["flow_valid"].reshape(b * n, 1, H, W) > 0) & \
        (prep["has_flow"][:, None] & vm).reshape(b * n, 1, 1, 1)
    if bool(valid.any()):
        err = (up - prep["flow"].reshape(b * n, 2, H, W).float()).norm(dim=1, keepdim=True)
        res["epe"] = float(err[valid].mean())
    pose_ok = vm & prep["has_pose"][:, None]
    if bool(pose_ok.any()):
        R = axis_angle_to_matrix(out["rotations"][-1].float())
        t = out["translations"][-1].float()
        R_gt, t_gt = prep["T_gt"][..., :3, :3].float(), prep["T_gt"][..., :3, 3].float()
        res["rot_deg"] = float(rotation_error_deg(R, R_gt)[pose_ok].mean())
        te = translation_error_deg(t, t_gt)[pose_ok]
        te = te[torch.isfinite(te)]
        if te.numel():
            res["trans_deg"] = float(te.mean())
    return res
