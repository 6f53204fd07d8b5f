"""FMD: the flow-motion network and the depth network with multi-view fusion, behind one module.

Example:
    >>> import torch, fmnet
    >>> model = fmnet.FMD(fmnet.FMDConfig.small()).eval()
    >>> K = torch.tensor([[[200., 0., 124.5], [0., 200., 94.5], [0., 0., 1.]]])
    >>> res = model.predict(torch.rand(1, 3, 190, 250), torch.rand(1, 2, 3, 190, 250), K)
    >>> res.depth.shape, res.R.shape, res.flows.shape
    (torch.Size([1, 1, 190, 250]), torch.Size([1, 2, 3, 3]), torch.Size([1, 2, 2, 190, 250]))
"""

from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

import fmgeo
from fmnet.blocks import resize_to, upsample_flow
from fmnet.checkpoint import (TRAINING_KIND, check_device, check_recorded_sha256, latest_training_checkpoint,
                              load_into, read_checkpoint, read_training_checkpoint, save_checkpoint,
                              torch_load_file)
from fmnet.config import FMDConfig
from fmnet.depth import DepthNet
from fmnet.flow_motion import FlowMotionNet, check_motion_prior
from fmnet.padding import InputPadder, default_size
from fmnet.photometric import MAX_ROTATION_RATIO, MIN_OVERLAP, support_from_flow
from fmnet.precision import autocast as precision_autocast
from fmnet.precision import resolve_precision

__all__ = ["FMD", "FMDResult", "load", "load_any_model", "DEFAULT_WEIGHTS", "STAGES", "parallax_validity",
           "triangulation_scale", "MIN_PARALLAX_DEG"]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "fmd_default.pt"
log = logging.getLogger(__name__)
STAGES = ("all", "flow", "depth")
_SCALE_EPS = 1e-6
MIN_PARALLAX_DEG = 0.5  # fmgeo.triangulate_depth's default: below it a pixel's depth is not determined by the motion
_MULTIPLE = 32
#: pixels the networks run at in :meth:`FMD.predict` (``working_size="auto"``) when an input has more: about
#: 320x256. Measured on the shared real pairs (docs/results.md, "The working size of predict"): at their own
#: size (640x480, 1241x376) the large motions of 20-frame indoor pairs and of driving leave the network's
#: search range, the poses fail (7-Scenes 66.7 deg, KITTI 54.7 deg translation), while at about this pixel count
#: they are 13.6 and 7.7 deg; small motions lose nothing measurable.
WORKING_PIXELS = 320 * 256
#: :meth:`FMD.predict`'s ``pose_refine`` values
POSE_REFINES = ("none", "tracks")
#: fewest corner tracks that must agree on a pose for ``pose_refine="tracks"`` to replace the network's
MIN_TRACK_INLIERS = 30
#: factor on :func:`fmgeo.pose_uncertainty_from_flow`'s rotation sigma for the network's dense flow, whose pixel errors
#: are correlated (the function assumes independent ones): the shipped weights on 64 generated scenes of the training
#: configuration (``python bench/pose_uncertainty.py --calibrate``, 2026-12-25)
ROTATION_SIGMA_FACTOR = 61.13


@dataclass
class FMDResult:
    """Output of :meth:`FMD.predict` at the input resolution.

    Attributes:
        depth: ``(B, 1, H, W)`` z-depth of the source, in units of the first valid target's translation norm
            (metric when that pose is known and metric; otherwise in units of the unit-length translation).
        R: ``(B, N, 3, 3)`` rotations of ``T_tgt_src`` (known ones where given).
        t: ``(B, N, 3)`` translations (unit length where predicted, as given where known).
        flows: ``(B, N, 2, H, W)`` source -> target flow in pixels of the input.
        T_tgt_src: ``(B, N, 4, 4)`` the same poses as matrices.
        valid: ``(B, 1, H, W)`` bool: pixels whose depth the motion determines, i.e. where
            :func:`fmgeo.triangulate_depth` of the flow and pose to at least one (unmasked) target succeeds:
            finite, in front of both cameras, parallax at least :data:`MIN_PARALLAX_DEG`. A target counts only
            when the images support its flow and pose (:attr:`overlap` at least
            :data:`fmnet.photometric.MIN_OVERLAP`, :attr:`translation_observable`): so ``valid`` is False
            everywhere for a target identical to the source, a pure rotation, or images that show nothing in
            common. ``depth`` itself is the network's value at every pixel; files written by ``fmd infer`` put 0
            where ``valid`` is False.
        parallax_deg: ``(B, 1, H, W)`` the largest parallax angle over the targets (degrees; 0 where the flow does
            not triangulate): the angle between the source ray and the target ray of ``x + w(x)``.
        overlap: ``(B, N)`` share of the source's textured pixels whose 7x7 patch matches the target warped by the
            flow (NCC >= 0.6, :func:`fmnet.photometric.flow_overlap`): about 0.4-0.8 for two views of one scene,
            near 0 for unrelated images, noise or a blank view (docs/results.md, "Answers that say when").
        translation_observable: ``(B, N)`` bool, False where the images say the translation is unobservable: for a
            target whose pose the network estimated, one pure rotation's warp explains the images at least as well
            as the flow (:func:`fmnet.photometric.rotation_photometric_ratio` <= 1), or the pose solve's own model
            selection (:func:`fmgeo.degeneracy_from_flow`) calls the flow a pure rotation. True for known poses.
        degeneracy: ``B`` lists of N kinds from :func:`fmgeo.degeneracy_from_flow` of the final flow and pose
            (``"rotation"``, ``"planar"`` or ``"none"``), for information.
        rotation_ratio: ``(B, N)`` the same call's ``rotation_ratio``: the inliers of the best pure rotation over
            those of the essential model, in the final flow (0 = the flow is far from any pure rotation). A
            reliability signal for an estimated translation on real frames, larger = less to trust: with the
            shipped weights on the held-out hand-held pairs, those under 0.03 had a median translation error of
            6.1 deg against 24.3 for the others (rank correlation with the error 0.68), on the KITTI stretch
            under 0.1 1.0 deg against 42.0 (0.81); not on the generated held-out scenes (0.25)
            (``bench/rotation_ratio_reliability.py``). Not a selector (docs/experiments.md,
            "Choosing the forward prior by the flow's rotation ratio").
        rotation_sigma_deg: ``(B, N)`` the rotation error to expect, degrees (at most 180; 0 for known poses): the
            first-order RMS rotation uncertainty of the pose given the final flow
            (:func:`fmgeo.pose_uncertainty_from_flow` at the working size) times :data:`ROTATION_SIGMA_FACTOR` for
            the correlation of a dense flow's errors. A ranking of the targets more than a calibrated interval:
            with the shipped weights its rank correlation with the rotation error is 0.49-0.71 on each held-out
            set (7-Scenes, HoloLens, KITTI, TUM rpy, KITTI right camera, generated), and the median error / sigma
            0.53 on the real pairs and 1.19 on the generated ones, 0.89 being exact (``bench/pose_uncertainty.py``).
            The same computation's translation sigma does not predict the translation error (rank correlation
            -0.27 to 0.09 within each set) and is not given (docs/experiments.md, "How wrong is the own pose?").
        track_inliers: ``(B, N)`` int64 with ``pose_refine="tracks"``: the corner tracks the refined pose explains
            (within 1 px); 0 where the network's own pose was kept (a known pose, a masked target, too few tracks
            or inliers). None without the refinement.
    """

    depth: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    flows: torch.Tensor
    T_tgt_src: torch.Tensor
    valid: torch.Tensor | None = None
    parallax_deg: torch.Tensor | None = None
    overlap: torch.Tensor | None = None
    translation_observable: torch.Tensor | None = None
    degeneracy: list | None = None
    rotation_ratio: torch.Tensor | None = None
    rotation_sigma_deg: torch.Tensor | None = None
    track_inliers: torch.Tensor | None = None


def _triangulate_targets(flows: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                         min_parallax_deg: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`fmgeo.triangulate_depth` of every target (float32, float64 for float64 flows): depth, valid and
    parallax, each ``(B, N, 1, H, W)``."""
    B, N = flows.shape[:2]
    H, W = flows.shape[-2:]
    dt = torch.float64 if flows.dtype == torch.float64 else torch.float32
    d, ok, par = fmgeo.triangulate_depth(flows.reshape(B * N, 2, H, W).to(dt),
                                         K.to(dt)[:, None].expand(B, N, 3, 3).reshape(B * N, 3, 3),
                                         R.reshape(B * N, 3, 3).to(dt), t.reshape(B * N, 3).to(dt),
                                         min_parallax_deg=min_parallax_deg, return_parallax=True)
    return d.reshape(B, N, 1, H, W), ok.reshape(B, N, 1, H, W), par.reshape(B, N, 1, H, W)


def parallax_validity(flows: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                      view_mask: torch.Tensor | None = None, min_parallax_deg: float = MIN_PARALLAX_DEG,
                      triangulated: tuple[torch.Tensor, ...] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Which source pixels the motion determines: :func:`fmgeo.triangulate_depth` per target, any target.

    Args:
        flows: ``(B, N, 2, H, W)`` source -> target flow in pixels of ``K``.
        K: ``(B, 3, 3)`` intrinsics.
        R: ``(B, N, 3, 3)``, ``t``: ``(B, N, 3)`` poses ``T_tgt_src`` (any translation length).
        view_mask: optional ``(B, N)`` bool: targets to use (default all).
        min_parallax_deg: the smallest parallax angle of a valid pixel.
        triangulated: the ``(depth, valid, parallax)`` of every target from an earlier triangulation with the same
            ``min_parallax_deg`` (``FMD.predict`` shares one between the validity and the depth scale).

    Returns:
        ``(valid (B, 1, H, W) bool, parallax_deg (B, 1, H, W) float)``: valid where at least one target
        triangulates the pixel; the largest parallax over the targets that triangulate it (0 elsewhere).
    """
    B, N = flows.shape[:2]
    H, W = flows.shape[-2:]
    dt = torch.float64 if flows.dtype == torch.float64 else torch.float32
    f = flows.reshape(B * N, 2, H, W).to(dt)
    Kn = K.to(dt)[:, None].expand(B, N, 3, 3).reshape(B * N, 3, 3)
    Rn = R.reshape(B * N, 3, 3).to(dt)
    if triangulated is None:
        triangulated = _triangulate_targets(flows, K, R, t, min_parallax_deg)
    ok = triangulated[1].reshape(B * N, 1, H, W)
    # parallax = angle between the source ray and the target ray, both in the source frame
    grid = fmgeo.pixel_grid(H, W, device=f.device, dtype=dt)
    ones = torch.ones(B * N, 1, H, W, device=f.device, dtype=dt)
    Kinv = torch.linalg.inv(Kn)
    src = (Kinv @ torch.cat([grid.expand(B * N, 2, H, W), ones], 1).flatten(2))
    tgt = Rn.transpose(-2, -1) @ Kinv @ torch.cat([grid + f, ones], 1).flatten(2)
    cos = ((src * tgt).sum(1) * torch.rsqrt(((src * src).sum(1) * (tgt * tgt).sum(1)).clamp_min(1e-16))).clamp(-1.0, 1.0)
    par = torch.rad2deg(torch.acos(cos)).reshape(B * N, 1, H, W)
    par = torch.where(ok & torch.isfinite(par), par, torch.zeros_like(par)).reshape(B, N, 1, H, W)
    ok = ok.reshape(B, N, 1, H, W)
    if view_mask is not None:
        m = view_mask.to(ok.device)[:, :, None, None, None]
        ok, par = ok & m, torch.where(m, par, torch.zeros_like(par))
    return ok.any(dim=1), par.amax(dim=1).float()


def triangulation_scale(depth: torch.Tensor, flows: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                        view_mask: torch.Tensor | None = None, min_parallax_deg: float = 1.0,
                        min_fraction: float = 0.02, triangulated: tuple[torch.Tensor, ...] | None = None
                        ) -> torch.Tensor:
    """The factor that puts a depth map on the scale of the flow's triangulation with the first valid target.

    The median over pixels of ``triangulated / depth``, where :func:`fmgeo.triangulate_depth` of the flow and pose
    to the first valid target (the depth's scale reference) succeeds with at least ``min_parallax_deg``; 1 where
    fewer than ``min_fraction`` of the pixels qualify (no usable parallax: nothing to take the scale from).

    Args:
        depth: ``(B, 1, H, W)``; flows ``(B, N, 2, H, W)``; K ``(B, 3, 3)``; R ``(B, N, 3, 3)``; t ``(B, N, 3)``.
        view_mask: optional ``(B, N)`` bool.
        triangulated: the ``(depth, valid, parallax)`` of every target, ``(B, N, 1, H, W)`` each, from a
            triangulation with a ``min_parallax_deg`` no larger than this one (its pixels are then selected by
            ``parallax >= min_parallax_deg``); None triangulates the first valid target here, in float64.

    Returns:
        ``(B,)`` scale factors (finite, positive).
    """
    B, N = flows.shape[:2]
    first = torch.zeros(B, dtype=torch.long, device=flows.device) if view_mask is None else \
        view_mask.to(torch.int64).argmax(dim=1).to(flows.device)
    idx = torch.arange(B, device=flows.device)
    if triangulated is None:
        dt = torch.float64
        tri, ok = fmgeo.triangulate_depth(flows[idx, first].to(dt), K.to(dt), R[idx, first].to(dt),
                                          t[idx, first].to(dt), min_parallax_deg=min_parallax_deg)
    else:
        tri, ok, par = (x[idx, first] for x in triangulated)
        dt = tri.dtype
        ok = ok & (par >= min_parallax_deg)
    d = depth.to(dt)
    ok = ok & (d > 0) & torch.isfinite(d) & (tri > 0)
    scales = torch.ones(B, dtype=depth.dtype, device=depth.device)
    for b in range(B):
        m = ok[b, 0]
        if int(m.sum()) >= max(16, min_fraction * m.numel()):
            r = (tri[b, 0][m] / d[b, 0][m]).median()
            if torch.isfinite(r) and r > 0:
                scales[b] = r.to(depth.dtype)
    return scales


def _target_support(source: torch.Tensor, targets: torch.Tensor, flows: torch.Tensor, K: torch.Tensor,
                    R: torch.Tensor, t: torch.Tensor, pose_known: torch.Tensor | None
                    ) -> tuple[torch.Tensor, torch.Tensor, list, torch.Tensor]:
    """Whether the images support each target's flow and pose: ``overlap (B, N)``, ``observable (B, N)`` bool, the
    kinds of :func:`fmgeo.degeneracy_from_flow` and its ``rotation_ratio (B, N)`` (see :class:`FMDResult`)."""
    B, N = flows.shape[:2]
    H, W = flows.shape[-2:]
    src = source.float()[:, None].expand(B, N, *source.shape[1:]).reshape(B * N, -1, H, W)
    tgt = targets.float().reshape(B * N, -1, H, W)
    f = flows.float().reshape(B * N, 2, H, W)
    Kn = K.float()[:, None].expand(B, N, 3, 3).reshape(B * N, 3, 3)
    _, overlap, ratio, _ = support_from_flow(src, tgt, f, Kn)
    deg = fmgeo.degeneracy_from_flow(f.double(), Kn.double(), R.reshape(B * N, 3, 3).double(),
                                     t.reshape(B * N, 3).double())
    rotation = torch.tensor([k == "rotation" for k in deg.kind], device=ratio.device)
    observable = ~((ratio <= MAX_ROTATION_RATIO) | rotation)
    if pose_known is not None:
        observable = observable | pose_known.reshape(-1).to(observable.device)
    kinds = [deg.kind[b * N:(b + 1) * N] for b in range(B)]
    return (overlap.reshape(B, N).to(flows.device), observable.reshape(B, N).to(flows.device), kinds,
            deg.rotation_ratio.reshape(B, N).to(device=flows.device, dtype=flows.dtype))


def rotation_sigma_deg(flows: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                       pose_known: torch.Tensor | None = None) -> torch.Tensor:
    """:attr:`FMDResult.rotation_sigma_deg` of the network's flows and poses: the rotation error to expect.

    Args:
        flows: ``(B, N, 2, H, W)`` the network's source -> target flows at the size it ran (its working size).
        K: ``(B, 3, 3)`` intrinsics of that size.
        R: ``(B, N, 3, 3)``, ``t``: ``(B, N, 3)`` (any non-zero length) the poses solved from those flows.
        pose_known: optional ``(B, N)`` bool: targets whose pose was given (0 there).

    Returns:
        ``(B, N)`` degrees, at most 180, in the dtype of ``flows``.
    """
    B, N = flows.shape[:2]
    H, W = flows.shape[-2:]
    Rn, tn = R.reshape(B * N, 3, 3).double(), t.reshape(B * N, 3).double()
    # a failed pose (non-finite, or t = 0) has no uncertainty to compute: 180, and a stand-in pose for the call
    failed = ~(torch.isfinite(Rn).flatten(1).all(1) & torch.isfinite(tn).all(1) & (tn.norm(dim=1) > 1e-12))
    if bool(failed.any()):
        Rn = torch.where(failed[:, None, None], torch.eye(3, dtype=Rn.dtype, device=Rn.device).expand_as(Rn), Rn)
        tn = torch.where(failed[:, None], tn.new_tensor([1.0, 0.0, 0.0]).expand_as(tn), tn)
    unc = fmgeo.pose_uncertainty_from_flow(flows.reshape(B * N, 2, H, W).double(),
                                           K.double()[:, None].expand(B, N, 3, 3).reshape(B * N, 3, 3), Rn, tn)
    sigma = (unc.rotation_sigma_deg * ROTATION_SIGMA_FACTOR).clamp(max=180.0)
    sigma = sigma.masked_fill(failed.to(sigma.device), 180.0).reshape(B, N)
    if pose_known is not None:
        sigma = sigma.masked_fill(pose_known.to(sigma.device), 0.0)
    return sigma.to(device=flows.device, dtype=flows.dtype)


def _check_bool(x: object, name: str, B: int, N: int) -> torch.Tensor:
    if not isinstance(x, torch.Tensor) or x.dtype != torch.bool or tuple(x.shape) != (B, N):
        got = f"{tuple(x.shape)} {x.dtype}" if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a (B, N) = ({B}, {N}) bool tensor, got {got}")
    return x


def _check_inputs(source, targets, K, T_tgt_src, pose_known, view_mask, multiple: int | None):
    """Validates the public inputs; returns ``(pose_known, view_mask)`` filled in."""
    if not isinstance(source, torch.Tensor) or source.dim() != 4 or source.shape[1] != 3:
        got = tuple(source.shape) if isinstance(source, torch.Tensor) else type(source).__name__
        raise ValueError(f"source must be a (B, 3, H, W) RGB tensor, got {got}")
    if not isinstance(targets, torch.Tensor) or targets.dim() != 5 or targets.shape[2] != 3:
        got = tuple(targets.shape) if isinstance(targets, torch.Tensor) else type(targets).__name__
        raise ValueError(f"targets must be a (B, N, 3, H, W) stack of RGB images, got {got}")
    B, N = targets.shape[:2]
    if N == 0:
        raise ValueError("targets must hold at least one target image (N = 0)")
    if targets.shape[0] != source.shape[0]:
        raise ValueError(f"batch mismatch: source has B = {source.shape[0]}, targets B = {targets.shape[0]}")
    if targets.shape[-2:] != source.shape[-2:]:
        raise ValueError(f"image sizes differ: source is {tuple(source.shape[-2:])} (H, W), targets are "
                         f"{tuple(targets.shape[-2:])}")
    if not source.is_floating_point() or not targets.is_floating_point():
        raise ValueError(f"source and targets must be float images in [0, 1], got {source.dtype}, {targets.dtype}")
    H, W = source.shape[-2:]
    if multiple is not None and (H % multiple or W % multiple):
        raise ValueError(f"source/targets size {H}x{W} (HxW) must be a multiple of {multiple} in forward(); "
                         "use predict() for any size")
    if not bool(torch.isfinite(source).all()):
        raise ValueError("source contains non-finite values")
    if not bool(torch.isfinite(targets).all()):
        raise ValueError("targets contain non-finite values")
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != (B, 3, 3):
        got = tuple(K.shape) if isinstance(K, torch.Tensor) else type(K).__name__
        raise ValueError(f"K must be a (B, 3, 3) = ({B}, 3, 3) intrinsics tensor, got {got}")
    fmgeo.check_intrinsics(K, "K")
    if T_tgt_src is not None:
        if not isinstance(T_tgt_src, torch.Tensor) or tuple(T_tgt_src.shape) != (B, N, 4, 4):
            got = tuple(T_tgt_src.shape) if isinstance(T_tgt_src, torch.Tensor) else type(T_tgt_src).__name__
            raise ValueError(f"T_tgt_src must be (B, N, 4, 4) = ({B}, {N}, 4, 4), got {got}")
        if pose_known is None:
            pose_known = torch.ones(B, N, dtype=torch.bool, device=targets.device)
        _check_bool(pose_known, "pose_known", B, N)
        T_used = T_tgt_src[pose_known].double()
        if not bool(torch.isfinite(T_used).all()):
            raise ValueError("T_tgt_src contains non-finite values where pose_known is True")
        if T_used.numel():
            R = T_used[:, :3, :3]
            err = (R.transpose(-2, -1) @ R - torch.eye(3, dtype=R.dtype, device=R.device)).abs().amax()
            det = torch.linalg.det(R)
            if err > 1e-3 or bool(((det - 1).abs() > 1e-3).any()):
                raise ValueError(f"T_tgt_src[..., :3, :3] must be rotations where pose_known is True "
                                 f"(|R^T R - I| = {err.item():.3g}, det in [{det.min().item():.3g}, "
                                 f"{det.max().item():.3g}])")
    elif pose_known is not None:
        _check_bool(pose_known, "pose_known", B, N)
        if bool(pose_known.any()):
            raise ValueError("pose_known marks known poses but T_tgt_src is None")
        pose_known = None
    if view_mask is not None:
        _check_bool(view_mask, "view_mask", B, N)
        if not bool(view_mask.any(dim=1).all()):
            bad = (~view_mask.any(dim=1)).nonzero().flatten().tolist()
            raise ValueError(f"view_mask has no valid target for batch elements {bad}")
    return pose_known, view_mask


def _check_track_images(images: object, B: int, N: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validates :meth:`FMD.predict`'s ``track_images`` for ``B`` sources of ``N`` targets."""
    if not isinstance(images, (tuple, list)) or len(images) != 3:
        raise ValueError(f"track_images must be a (source, targets, K) tuple, got {type(images).__name__}"
                         + (f" of {len(images)}" if isinstance(images, (tuple, list)) else ""))
    src, tgt, K = images
    try:
        _check_inputs(src, tgt, K, None, None, None, None)
        _check_predict_inputs(src, tgt, None, None)
    except ValueError as exc:
        raise ValueError(f"track_images: {exc}") from None
    if tuple(tgt.shape[:2]) != (B, N):
        raise ValueError(f"track_images: targets must be (B, N, ...) = ({B}, {N}, ...) like the inputs, got "
                         f"{tuple(tgt.shape[:2])}")
    return src, tgt, K


def _check_predict_inputs(source, targets, T_tgt_src, pose_known) -> None:
    """Checks of :meth:`FMD.predict` beyond :func:`_check_inputs` (training batches may be augmented past [0, 1])."""
    for name, x in (("source", source), ("targets", targets)):
        lo, hi = float(x.min()), float(x.max())
        if lo < -1e-3 or hi > 1.0 + 1e-3:
            hint = " (8-bit values? divide by 255)" if hi > 1.5 else ""
            raise ValueError(f"{name} must hold values in [0, 1], got [{lo:.4g}, {hi:.4g}]{hint}")
    if T_tgt_src is not None and pose_known is not None and bool(pose_known.any()):
        norms = T_tgt_src[..., :3, 3].double().norm(dim=-1)
        zero = pose_known & (norms < 1e-9)
        if bool(zero.any()):
            b, n = (int(i) for i in zero.nonzero()[0])
            raise ValueError(f"T_tgt_src[{b}, {n}] is a known pose with zero translation: with no baseline the depth "
                             "is undetermined (pass pose_known False there to let the network estimate it)")


class FMD(nn.Module):
    """Flow-motion network + depth network with multi-view fusion.

    Args:
        config: :class:`~fmnet.config.FMDConfig` (None = the paper's).

    Attributes:
        flow_motion: the :class:`~fmnet.flow_motion.FlowMotionNet`.
        depth_net: the :class:`~fmnet.depth.DepthNet`.
    """

    def __init__(self, config: FMDConfig | None = None) -> None:
        super().__init__()
        if config is not None and not isinstance(config, FMDConfig):
            raise ValueError(f"config must be an FMDConfig or None, got {type(config).__name__}")
        self.config = config or FMDConfig()
        self.flow_motion = FlowMotionNet(self.config)
        self.depth_net = DepthNet(self.config, self.flow_motion.feature_channels)
        #: precision of :meth:`predict` when its ``precision`` is None ("fp32", "bf16" or "auto"; see
        #: fmnet/precision.py); the CLI sets it from ``--precision``. ``"auto"``: bf16 where the hardware runs it
        #: natively (the same accuracy at 0.72-0.83x the time, docs/performance.md), fp32 elsewhere and for
        #: float64 models; ``"fp32"`` for results that do not depend on the CPU's instruction set.
        self.default_precision = "auto"
        #: pixel count :meth:`predict` (``working_size="auto"``) shrinks larger inputs to; None = never
        self.working_pixels: int | None = WORKING_PIXELS
        #: :meth:`predict`'s ``pose_refine`` when it is None: ``"tracks"`` (since 2026-12-25: the pose solved on
        #: corner tracks at the input's resolution; on the 44 held-out real pairs 0.38x the rotation and 0.49x the
        #: translation error of the network's own pose, docs/results.md) or ``"none"``
        self.default_pose_refine = "tracks"

    def forward(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                T_tgt_src: torch.Tensor | None = None, pose_known: torch.Tensor | None = None,
                view_mask: torch.Tensor | None = None, stage: str = "all") -> dict:
        """Training forward pass.

        Args:
            source: ``(B, 3, H, W)`` in [0, 1], ``H, W`` multiples of 32.
            targets: ``(B, N, 3, H, W)``, ``N >= 1``.
            K: ``(B, 3, 3)`` intrinsics in pixels of ``(H, W)``.
            T_tgt_src: ``(B, N, 4, 4)`` known poses (optional).
            pose_known: ``(B, N)`` bool: which entries of ``T_tgt_src`` replace the network's pose (default all,
                when ``T_tgt_src`` is given).
            view_mask: ``(B, N)`` bool: which targets exist (fusion averages over these only; default all).
            stage: ``"all"``; ``"flow"`` (flow-motion only, no depth keys); ``"depth"`` (the flow-motion network
                runs without gradient, for training the depth network with it frozen).

        Returns:
            dict with ``flows`` (5 tensors, level 5 -> 1, ``(B, N, 2, H / 2**l, W / 2**l)`` in that level's
            pixels), ``rotations`` / ``translations`` (``(B, N, 3)`` per pose level, coarse to fine: levels 3, 2,
            1, or only level 1 when ``config.joint`` is False; the network's own outputs), ``R (B, N, 3, 3)`` and
            ``t (B, N, 3)`` (final, known poses substituted) and, unless ``stage == "flow"``, ``log_depths``
            (levels 3, 2, 1, ``(B, 1, H / 2**l, W / 2**l)``) and ``depth (B, 1, H, W)``, both in units of the
            norm of the first valid target's translation (``depth = exp`` of the upsampled level-1 log-depth).
        """
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        pose_known, view_mask = _check_inputs(source, targets, K, T_tgt_src, pose_known, view_mask, _MULTIPLE)
        return self._forward(source, targets, K, T_tgt_src, pose_known, view_mask, stage)

    def _forward(self, source, targets, K, T_tgt_src, pose_known, view_mask, stage, motion_prior=None):
        dtype = next(self.parameters()).dtype
        source, targets, K = source.to(dtype), targets.to(dtype), K.to(dtype)
        R_known = t_known = None
        if T_tgt_src is not None:
            R_known, t_known = T_tgt_src[..., :3, :3].to(dtype), T_tgt_src[..., :3, 3].to(dtype)
            R_known = torch.where(pose_known[..., None, None], R_known, torch.eye(3, dtype=dtype,
                                                                                 device=R_known.device))
            t_known = torch.where(pose_known[..., None], t_known, torch.zeros_like(t_known))
        frozen = stage == "depth"
        with torch.no_grad() if frozen else contextlib.nullcontext():
            out = self.flow_motion(source, targets, K, R_known, t_known, pose_known, motion_prior)
        features = out.pop("features")
        if stage == "flow":
            return out
        B, N = targets.shape[:2]
        t = out["t"]
        first = (view_mask.int().argmax(dim=1) if view_mask is not None
                 else torch.zeros(B, dtype=torch.long, device=t.device))
        scale = t.detach()[torch.arange(B, device=t.device), first].norm(dim=-1).clamp(min=_SCALE_EPS)  # (B,)
        t_n = t / scale[:, None, None]
        log_depths = self.depth_net(source, out["flows"][-1].flatten(0, 1), features, K, out["R"], t_n,
                                    view_mask)
        log_scale = scale.log()[:, None, None, None]
        out["depth"] = torch.exp(resize_to(log_depths[-1], source.shape[-2:])) * scale[:, None, None, None]
        out["log_depths"] = [ld + log_scale for ld in log_depths]
        return out

    def _resolve_precision(self, precision: str | None, device: torch.device) -> str:
        """``"fp32"`` or ``"bf16"`` for :meth:`predict`'s ``precision`` (None = :attr:`default_precision`);
        ``"auto"`` stays fp32 for a model whose parameters are not float32 (a float64 model is run for its
        precision)."""
        requested = self.default_precision if precision is None else precision
        if requested == "auto" and next(self.parameters()).dtype != torch.float32:
            return "fp32"
        return resolve_precision(requested, device)

    @torch.no_grad()
    def predict(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                T_tgt_src: torch.Tensor | None = None, pose_known: torch.Tensor | None = None,
                view_mask: torch.Tensor | None = None, precision: str | None = None,
                depth_scale: str = "triangulation",
                working_size: str | tuple[int, int] | None = "auto",
                motion_prior: str | None = None, derotate: int = 0,
                pose_refine: str | None = None,
                track_images: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> FMDResult:
        """Inference on images of any size (replicate-padded at the right/bottom to a multiple of 32).

        Images with more pixels than :attr:`working_pixels` (default :data:`WORKING_PIXELS`, about 320x256) are
        shrunk to about that many, with their aspect and ``K`` scaled to match, and the outputs are brought back
        to the input size (flows bilinearly with their vectors scaled, depth and parallax bilinearly, ``valid``
        where more than half of the interpolation weight is valid); the poses do not depend on the size. The
        network's search range is a share of the image: at 640x480 and more, the motions of wide-ish indoor pairs
        and of driving leave it (``working_size``).

        Args:
            source: ``(B, 3, H, W)`` in [0, 1].
            targets: ``(B, N, 3, H, W)``.
            K: ``(B, 3, 3)`` intrinsics in pixels of ``(H, W)`` (unchanged by the right/bottom padding).
            T_tgt_src: ``(B, N, 4, 4)`` known poses (optional, see :meth:`forward`).
            pose_known: ``(B, N)`` bool (default: all given poses are known).
            view_mask: ``(B, N)`` bool (default: all targets valid).
            precision: ``"fp32"``, ``"bf16"`` (the networks under ``torch.autocast`` in bfloat16, the geometry in
                float32) or ``"auto"`` (bf16 where the CPU has AMX or AVX-512 bf16 or the GPU has bf16, else fp32,
                logged once; see fmnet/precision.py; a float64 model runs ``"auto"`` in fp32); None =
                :attr:`default_precision` (``"auto"`` unless set; since 2026-12-25, before ``"fp32"``: on an AMD
                EPYC with AVX-512-BF16, 2 threads, 227 against 281 ms at 320x256 with the same accuracy on the
                held-out real and generated pairs, docs/performance.md). Pass ``"fp32"`` for results that do not
                depend on the CPU. The outputs are float32 (float64 for a float64 model) in every precision.
            depth_scale: ``"triangulation"`` (default): the network's depth is multiplied by
                :func:`triangulation_scale`, the median ratio of its own flow's triangulation (with the pose to the
                first valid target) to the depth, so the scale comes from the geometry: metric poses give metric
                depth. Measured: given the true poses, the network's depth alone was 1.8-2.5x the ground truth on
                7-Scenes while the triangulation of its flow was 1.05-1.35x (docs/results.md). ``"network"``: the
                network's depth as it is.
            working_size: ``"auto"`` (default): shrink inputs of more than :attr:`working_pixels` pixels to
                about that many (sides multiples of 32, the images' aspect: 640x480 -> 320x256, 1241x376 ->
                512x160); ``None``: the networks run at the input size; ``(W, H)``: at that size.
            motion_prior: None (default) or ``"forward"``: the camera moves (mostly) along its optical axis, as a
                vehicle's or a walking person's front camera does. The coarsest pose level's solve then starts from
                forward motion instead of its own weighted 8-point, whose basin is a wrong one on driving (the
                finer levels search along the pose they are given and cannot leave it). Measured on the KITTI
                stretch at 512x160: own translation 56.5 -> 4.5 deg (median, 17 pairs), while on 7-Scenes
                (sideways hand-held motion) it is 16.6 -> 59.2: a prior for forward-moving cameras only
                (docs/results.md, "A motion prior for forward-moving cameras"). Essential pose solver only.
            derotate: 0 (default) or the number of further passes, each on the targets turned back by the rotation
                so far (:mod:`fmnet.derotation`: warped by ``K R^T K^-1``, border pixels repeated), composing
                ``R = R_so_far R'``, ``t = R_so_far t'``. Each pass costs one more predict. The flows are carried
                back to the targets; ``depth``, ``valid``, ``parallax_deg`` (which a turn of the target camera
                does not change), ``overlap`` and the degeneracy outputs are those of the last pass. Measured
                with the shipped weights (``bench/derotation.py``, 2 passes more): generated held-out scenes
                52.2 -> 31.2 deg translation (64 scenes), but a null on 64 new scenes of the same
                configuration (40.1 -> 32.5, B/A 0.98) and on the 44 held-out real pairs (7-Scenes rotation worse,
                HoloLens and TUM better) (docs/experiments.md).

            pose_refine: ``"none"`` (the network's pose) or ``"tracks"``: corners of the source tracked into each
                target by pyramidal Lucas-Kanade at the input's own resolution, started from the network's flow
                (:func:`fmnet.tracks.tracks_from_flow`), and the pose solved on the tracks
                (:func:`fmnet.tracks.pose_from_tracks`: RANSAC 8-point hypotheses and the network's pose as
                candidates, the best refined on the Sampson error); the network's pose is kept where fewer than
                :data:`MIN_TRACK_INLIERS` tracks, or under half of them, agree (``track_inliers`` says which). The
                validity, triangulation scale and support outputs then use the refined pose; the depth network's
                output and the flows stay the network's. None = :attr:`default_pose_refine`.
            track_images: ``(source (B, 3, H', W'), targets (B, N, 3, H', W'), K (B, 3, 3))``: the same views at
                another resolution (typically the originals the inputs were shrunk from) for the tracks of
                ``pose_refine="tracks"`` to run on; the outputs stay at the input size. None (default): the
                inputs, or the images predict itself shrank to its working size. Not with ``derotate``.

        Returns:
            :class:`FMDResult` at the input resolution, with ``valid`` / ``parallax_deg`` saying where the motion
            determines the depth (see :class:`FMDResult`).

        Raises:
            ValueError: bad shapes or intrinsics, images with values outside ``[0, 1]`` (e.g. 0..255), a known
                pose whose translation is zero (depth undetermined).
        """
        if depth_scale not in ("triangulation", "network"):
            raise ValueError(f"depth_scale must be 'triangulation' or 'network', got {depth_scale!r}")
        refine = self.default_pose_refine if pose_refine is None else pose_refine
        if refine not in POSE_REFINES:
            raise ValueError(f"pose_refine must be one of {POSE_REFINES} or None, got {refine!r}")
        check_motion_prior(motion_prior)
        if isinstance(derotate, bool) or not isinstance(derotate, int) or derotate < 0:
            raise ValueError(f"derotate must be an int >= 0 (the number of derotated passes), got {derotate!r}")
        pose_known, view_mask = _check_inputs(source, targets, K, T_tgt_src, pose_known, view_mask, None)
        _check_predict_inputs(source, targets, T_tgt_src, pose_known)
        full = None
        if track_images is not None:
            if derotate:
                raise ValueError("track_images cannot be combined with derotate (the derotated passes track the "
                                 "turned targets)")
            full = _check_track_images(track_images, targets.shape[0], targets.shape[1])
        if derotate:
            return self._predict_derotated(derotate, source, targets, K, T_tgt_src, pose_known, view_mask,
                                           precision, depth_scale, working_size, motion_prior, refine)
        H, W = source.shape[-2:]
        size = _working_size(working_size, int(W), int(H), self.working_pixels)
        if size != (W, H):
            return self._predict_resized(size, source, targets, K, T_tgt_src, pose_known, view_mask, precision,
                                         depth_scale, motion_prior, refine, full)
        return self._predict_native(source, targets, K, T_tgt_src, pose_known, view_mask, precision, depth_scale,
                                    motion_prior, refine, full)

    def _predict_native(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                        T_tgt_src: torch.Tensor | None, pose_known: torch.Tensor, view_mask: torch.Tensor | None,
                        precision: str | None, depth_scale: str, motion_prior: str | None, refine: str,
                        full: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None) -> FMDResult:
        """:meth:`predict` with the networks at the input's size; ``full``: the images and ``K`` the inputs were
        shrunk from (the tracks of ``pose_refine="tracks"`` run on them)."""
        H, W = source.shape[-2:]
        padder = InputPadder(H, W, _MULTIPLE)
        # eval mode for the call; the walk over the ~600 modules only when some module is in training mode
        was_training = [m for m in self.modules() if m.training]
        if was_training:
            self.eval()
        device = next(self.parameters()).device
        mode = self._resolve_precision(precision, device)
        try:
            with precision_autocast(mode, device):
                out = self._forward(padder.pad(source), padder.pad(targets), K, T_tgt_src, pose_known, view_mask,
                                    "all", motion_prior)
        finally:
            for m in was_training:
                m.training = True
        if mode != "fp32":  # documented output dtype: the model's (float32), whatever the compute dtype
            dt = next(self.parameters()).dtype
            out = {k: (v.to(dt) if isinstance(v, torch.Tensor) and v.is_floating_point() else
                       [x.to(dt) for x in v] if isinstance(v, list) else v) for k, v in out.items()}
        B, N = targets.shape[:2]
        flow = upsample_flow(out["flows"][-1].flatten(0, 1)).reshape(B, N, 2, *padder.padded_size)
        R, t = out["R"], out["t"]
        flows = padder.unpad(flow)
        track_inliers = None
        if refine == "tracks":
            R, t, track_inliers = _refine_with_tracks(*(full or (source, targets, K)), flows, R, t, pose_known,
                                                      view_mask)
        T = fmgeo.pose_from_rt(R.reshape(-1, 3, 3), t.reshape(-1, 3)).reshape(B, N, 4, 4)
        tri = _triangulate_targets(flows, K, R, t, MIN_PARALLAX_DEG)  # one triangulation for both uses
        overlap, observable, kinds, rot_ratio = _target_support(source, targets, flows, K, R, t, pose_known)
        rot_sigma = rotation_sigma_deg(flows, K, R, t, pose_known)
        usable = (overlap >= MIN_OVERLAP) & observable
        valid, parallax = parallax_validity(flows, K, R, t, usable if view_mask is None else view_mask & usable,
                                            triangulated=tri)
        depth = padder.unpad(out["depth"])
        if depth_scale == "triangulation":
            depth = depth * triangulation_scale(depth, flows, K, R, t, view_mask, triangulated=tri)[:, None, None, None]
        return FMDResult(depth=depth, R=R, t=t, flows=flows, T_tgt_src=T, valid=valid, parallax_deg=parallax,
                         overlap=overlap, translation_observable=observable, degeneracy=kinds,
                         rotation_ratio=rot_ratio, rotation_sigma_deg=rot_sigma, track_inliers=track_inliers)

    def _predict_resized(self, size: tuple[int, int], source: torch.Tensor, targets: torch.Tensor,
                         K: torch.Tensor, T_tgt_src: torch.Tensor | None, pose_known: torch.Tensor,
                         view_mask: torch.Tensor | None, precision: str | None, depth_scale: str,
                         motion_prior: str | None = None, refine: str = "none",
                         full: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> FMDResult:
        """:meth:`predict` with the networks at ``size = (w, h)``, the outputs at the input size (the tracks on
        ``full``, default the inputs)."""
        import torch.nn.functional as F

        B, N, _, H, W = targets.shape
        w, h = size
        sx, sy = w / W, h / H

        def shrink(x: torch.Tensor) -> torch.Tensor:  # antialiased bilinear: a convex combination, kept in [0, 1]
            return F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False,
                                 antialias=True).clamp_(0.0, 1.0)

        def grow(x: torch.Tensor) -> torch.Tensor:
            return F.interpolate(x, size=(int(H), int(W)), mode="bilinear", align_corners=False)

        r = self._predict_native(shrink(source), shrink(targets.flatten(0, 1)).unflatten(0, (B, N)),
                                 fmgeo.scale_intrinsics(K, sx, sy), T_tgt_src, pose_known, view_mask, precision,
                                 depth_scale, motion_prior, refine, full or (source, targets, K))
        vec = torch.tensor([1.0 / sx, 1.0 / sy], dtype=r.flows.dtype, device=r.flows.device).view(1, 2, 1, 1)
        flows = (grow(r.flows.flatten(0, 1)) * vec).unflatten(0, (B, N))
        valid = grow(r.valid.to(r.depth.dtype)) > 0.5 if r.valid is not None else None
        parallax = grow(r.parallax_deg) if r.parallax_deg is not None else None
        return FMDResult(depth=grow(r.depth), R=r.R, t=r.t, flows=flows, T_tgt_src=r.T_tgt_src, valid=valid,
                         parallax_deg=parallax, overlap=r.overlap, translation_observable=r.translation_observable,
                         degeneracy=r.degeneracy, rotation_ratio=r.rotation_ratio,
                         rotation_sigma_deg=r.rotation_sigma_deg, track_inliers=r.track_inliers)

    def _predict_derotated(self, passes: int, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                           T_tgt_src: torch.Tensor | None, pose_known: torch.Tensor,
                           view_mask: torch.Tensor | None, precision: str | None, depth_scale: str,
                           working_size: str | tuple[int, int] | None, motion_prior: str | None,
                           refine: str = "none") -> FMDResult:
        """:meth:`predict` with ``passes`` more passes on the targets derotated by the rotation so far."""
        import dataclasses

        from fmnet.derotation import derotate_images, derotation_homography, flow_through_homography

        B, N, C, H, W = targets.shape
        common = dict(pose_known=pose_known, view_mask=view_mask, precision=precision, depth_scale=depth_scale,
                      working_size=working_size, motion_prior=motion_prior, pose_refine=refine)
        r = self.predict(source, targets, K, T_tgt_src, **common)
        R_so_far = r.R.to(torch.float64).reshape(B * N, 3, 3)
        K_n = K[:, None].expand(B, N, 3, 3).reshape(B * N, 3, 3)
        eye = torch.eye(3, dtype=torch.float64, device=R_so_far.device).expand_as(R_so_far)
        for _ in range(passes):
            finite = torch.isfinite(R_so_far).flatten(1).all(dim=1)[:, None, None]
            R_so_far = torch.where(finite, R_so_far, eye)  # a failed pose turns nothing back
            M = derotation_homography(K_n, R_so_far)  # float64
            warped, _ = derotate_images(targets.reshape(B * N, C, H, W), M)
            T_in = None
            if T_tgt_src is not None:  # known poses seen from the turned camera: R_so_far^T T
                T_in = T_tgt_src.to(torch.float64).reshape(B * N, 4, 4).clone()
                T_in[:, :3] = R_so_far.transpose(-1, -2) @ T_in[:, :3]
                T_in = T_in.reshape(B, N, 4, 4).to(T_tgt_src.dtype)
            r = self.predict(source, warped.reshape(B, N, C, H, W), K, T_in, **common)
            R_last = R_so_far
            R_so_far = R_so_far @ r.R.to(torch.float64).reshape(B * N, 3, 3)
        t = (R_last @ r.t.to(torch.float64).reshape(B * N, 3, 1)).reshape(B, N, 3)
        R = R_so_far.reshape(B, N, 3, 3)
        if T_tgt_src is not None and bool(pose_known.any()):  # the given poses exactly, not through rounding
            known = pose_known[..., None, None]
            R = torch.where(known, T_tgt_src[..., :3, :3].to(R.dtype), R)
            t = torch.where(pose_known[..., None], T_tgt_src[..., :3, 3].to(t.dtype), t)
        dt = r.R.dtype
        R, t = R.to(dt), t.to(dt)
        flows, _ = flow_through_homography(r.flows.reshape(B * N, 2, H, W), torch.linalg.inv(M))
        T = fmgeo.pose_from_rt(R.reshape(-1, 3, 3), t.reshape(-1, 3)).reshape(B, N, 4, 4)
        return dataclasses.replace(r, R=R, t=t, T_tgt_src=T, flows=flows.reshape(B, N, 2, H, W))

    def save(self, path: str | os.PathLike, extra: dict | None = None, half: bool = False) -> Path:
        """Write a checkpoint (see :func:`fmnet.checkpoint.save_checkpoint`)."""
        return save_checkpoint(self, path, extra=extra, half=half)

    @classmethod
    def load(cls, path: str | os.PathLike, map_location: str | torch.device = "cpu") -> FMD:
        """Build the model of a checkpoint's config and load its weights (strict)."""
        ckpt = read_checkpoint(path, map_location=map_location)
        try:
            config = FMDConfig.from_dict(ckpt["config"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: invalid config in checkpoint: {exc}") from exc
        model = cls(config)
        load_into(model, ckpt)
        return model.to(map_location)

    def num_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)


def _refine_with_tracks(source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor, flows: torch.Tensor,
                        R: torch.Tensor, t: torch.Tensor, pose_known: torch.Tensor | None,
                        view_mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``pose_refine="tracks"``: each predicted target's pose solved on corner tracks of the images ``source
    (B, 3, H, W)``, ``targets (B, N, 3, H, W)`` (intrinsics ``K``) started from ``flows (B, N, 2, h, w)``.

    Returns ``R (B, N, 3, 3)``, ``t (B, N, 3)`` (the network's where the tracks do not decide) and the inlier
    counts ``(B, N)``."""
    from fmnet.tracks import pose_from_tracks, tracks_from_flows

    B, N = flows.shape[:2]
    R, t = R.clone(), t.clone()
    counts = torch.zeros(B, N, dtype=torch.int64, device=R.device)
    for b in range(B):
        todo = [n for n in range(N) if not ((pose_known is not None and bool(pose_known[b, n])) or (
            view_mask is not None and not bool(view_mask[b, n])))]
        if not todo:
            continue
        # the source's corners and pyramid once for all its targets
        tracks = tracks_from_flows(source[b], targets[b, todo], flows[b, todo].detach())
        for n, tr in zip(todo, tracks):
            if len(tr.src) < MIN_TRACK_INLIERS:
                continue
            tp = pose_from_tracks(tr.src, tr.tgt, K[b], init=(R[b, n].detach(), t[b, n].detach()))
            if tp.inliers < max(MIN_TRACK_INLIERS, 0.5 * len(tr.src)) or not bool(
                    torch.isfinite(tp.R).all() and torch.isfinite(tp.t).all()):
                continue
            R[b, n], t[b, n] = tp.R.to(R.dtype), tp.t.to(t.dtype)
            counts[b, n] = tp.inliers
    return R, t, counts


def _working_size(working_size: str | tuple[int, int] | None, W: int, H: int,
                  pixels: int | None) -> tuple[int, int]:
    """The ``(w, h)`` :meth:`FMD.predict` runs the networks at for a ``W x H`` input (``(W, H)``: unchanged).

    Raises:
        ValueError: an unknown string, or a size that is not two positive ints of at least 32.
    """
    if working_size is None:
        return W, H
    if isinstance(working_size, str):
        if working_size != "auto":
            raise ValueError(f"working_size must be 'auto', None or (W, H), got {working_size!r}")
        if pixels is None or W * H <= pixels:
            return W, H
        w, h = default_size(W, H, pixels, _MULTIPLE)
        return (w, h) if w * h < W * H else (W, H)
    try:
        w, h = (int(v) for v in working_size)
        ok = all(float(v) == int(v) for v in working_size) and min(w, h) >= _MULTIPLE
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"working_size must be 'auto', None or (W, H) with both sides ints >= {_MULTIPLE}, "
                         f"got {working_size!r}")
    return w, h


def load(path: str | os.PathLike | None = None, device: str | torch.device = "cpu") -> FMD:
    """Load an FMD checkpoint in eval mode; ``None`` = the shipped weights ``fmnet/weights/fmd_default.pt``.

    The shipped file is checked against the sha256 of its record (``fmd_default.json``) before it is read.

    Raises:
        FileNotFoundError: the file is missing (the message names the path and how to make the shipped weights).
        ValueError: ``device`` is not a device of this machine (e.g. ``"cuda"`` without CUDA), the shipped file does
            not match its recorded sha256, or the file is not an FMD checkpoint.
    """
    check_device(device)
    p = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not p.is_file():
        if path is None:
            raise FileNotFoundError(
                f"shipped weights not found at {p}: make them with `fmd train --config fmnet/configs/cpu_small.toml "
                "--out runs/shipped` (it exports fmnet/weights/fmd_default.pt; see docs/training.md), or pass the "
                "path of a checkpoint to fmnet.load(path)")
        raise FileNotFoundError(f"checkpoint not found: {p}")
    if p.resolve() == DEFAULT_WEIGHTS.resolve() and not check_recorded_sha256(p):
        log.warning("the shipped weights %s have no sha256 record (%s) to be checked against", p,
                    p.with_suffix(".json").name)
    return FMD.load(p, map_location=device).eval()


def load_any_model(path: str | os.PathLike | None, device: str | torch.device = "cpu") -> FMD:
    """An FMD in eval mode from an ``FMD.save`` file, a training checkpoint (``last.pt``) or a run folder.

    Needs no optional dependency (``fmd train``'s checkpoints are read by :mod:`fmnet.checkpoint`, not
    :mod:`fmnet.train`).

    Args:
        path: file, run folder (its ``checkpoints/best.pt``, else ``last.pt``), or None = the shipped weights.
        device: where the model goes.

    Raises:
        FileNotFoundError: nothing to load at ``path``.
        ValueError: the file is not an FMD checkpoint, or ``device`` is not a device of this machine.
    """
    if path is None:
        return load(None, device=device)
    p = Path(path)
    if p.is_dir():
        best = p / "checkpoints" / "best.pt"
        p = best if best.is_file() else (latest_training_checkpoint(p) or best)
    if not p.is_file():
        raise FileNotFoundError(f"weights: no checkpoint at {path}")
    raw = torch_load_file(p, "weights")
    if isinstance(raw, dict) and raw.get("kind") == TRAINING_KIND:
        ckpt = read_training_checkpoint(p)
        model = FMD(FMDConfig.from_dict(ckpt["model_config"]))
        model.load_state_dict(ckpt["model"], strict=True)
        return model.to(check_device(device)).eval()
    return FMD.load(p, map_location=device).eval()

