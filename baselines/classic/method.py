"""The classic pipeline as an evaluation method: per-target SIFT/8-point/BA poses, one depth scale, plane-sweep SGM."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from baselines.classic._inputs import check_intrinsics_3x3
from baselines.classic.errors import ClassicFailure
from baselines.classic.features import sift_features
from baselines.classic.plane_sweep import PlaneSweepConfig, plane_sweep_sgm
from baselines.classic.pose import PoseConfig, TwoViewGeometry, estimate_two_view

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClassicConfig:
    """Options of :class:`ClassicMethod`.

    Attributes:
        pose: SIFT / RANSAC / bundle-adjustment options.
        sweep: plane-sweep and SGM options.
        depth: compute dense depth (otherwise ``depth`` is all zeros).
        depth_percentiles: percentiles of the sparse inlier depths of the first pair that bound the sweep.
        depth_margin: the sweep covers ``[p_lo / margin, p_hi * margin]`` of those percentiles.
        min_common_points: inliers a target must share with the first target (same source keypoint) for its
            translation to be put on the first target's scale; with fewer, it is left out of the depth.
    """

    pose: PoseConfig = field(default_factory=PoseConfig)
    sweep: PlaneSweepConfig = field(default_factory=PlaneSweepConfig)
    depth: bool = True
    depth_percentiles: tuple = (2.0, 98.0)
    depth_margin: float = 1.5
    min_common_points: int = 8


def _scale_to_first(first: TwoViewGeometry, other: TwoViewGeometry, min_common: int) -> tuple[float | None, int]:
    """Factor putting ``other``'s unit translation on ``first``'s scale, from depths of shared source keypoints."""
    d0 = dict(zip(first.src_index.tolist(), first.depth.tolist()))
    ratios = [d0[k] / d for k, d in zip(other.src_index.tolist(), other.depth.tolist())
              if k in d0 and d0[k] > 0 and d > 0]
    if len(ratios) < min_common:
        return None, len(ratios)
    return float(np.median(ratios)), len(ratios)


def _check_inputs(source, targets, K) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    if not isinstance(source, torch.Tensor) or source.ndim != 3 or source.shape[0] != 3:
        raise ValueError(f"source: expected a (3, H, W) tensor, got "
                         f"{tuple(source.shape) if isinstance(source, torch.Tensor) else type(source).__name__}")
    if not isinstance(targets, torch.Tensor) or targets.ndim != 4 or targets.shape[1] != 3:
        raise ValueError(f"targets: expected an (N, 3, H, W) tensor, got "
                         f"{tuple(targets.shape) if isinstance(targets, torch.Tensor) else type(targets).__name__}")
    if targets.shape[0] < 1:
        raise ValueError("targets: need at least one target")
    if targets.shape[2:] != source.shape[1:]:
        raise ValueError(f"targets: image sizes differ from source, {tuple(targets.shape[2:])} vs "
                         f"{tuple(source.shape[1:])}")
    for name, x in (("source", source), ("targets", targets)):
        if not torch.isfinite(x).all():
            raise ValueError(f"{name}: contains non-finite values")
    return source.detach().cpu().float(), targets.detach().cpu().float(), check_intrinsics_3x3(K, "K")


class ClassicMethod:
    """SIFT + normalised 8-point LO-RANSAC + two-view bundle adjustment + plane-sweep/SGM depth.

    Each target's pose is estimated separately against the source (source keypoints are detected once). The first
    target's translation has unit length and defines the depth unit; every other target's translation is rescaled
    by the median ratio of the depths its inliers and the first pair's inliers give to the same source keypoints.
    A target without enough shared keypoints keeps a unit translation and is left out of the depth (listed in
    ``info["depth_targets"]``). The sweep's depth range comes from the first pair's sparse inlier depths.

    Call: ``method(source (3, H, W), targets (N, 3, H, W), K (3, 3)) -> dict`` with ``R (N, 3, 3)``, ``t (N, 3)``,
    ``depth (H, W)`` (0 = invalid), ``failed`` (True when any target's pose failed; the failed targets then have
    ``R = I`` and ``t = 0``, and the depth uses the others if the first succeeded) and ``info``. Tensors are float32
    on the CPU.

    Args:
        config: pipeline options.
    """

    name = "classic"

    def __init__(self, config: ClassicConfig | None = None):
        self.config = config or ClassicConfig()

    def __call__(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor) -> dict:
        """Run the pipeline on one sample (see the class docstring)."""
        src, tgts, Kd = _check_inputs(source, targets, K)
        cfg = self.config
        n, (H, W) = tgts.shape[0], src.shape[1:]
        t0 = time.perf_counter()
        feats = sift_features(src, cfg.pose.sift)
        geos: list[TwoViewGeometry | None] = []
        per_target: list[dict] = []
        for i in range(n):
            try:
                g = estimate_two_view(src, tgts[i], Kd, cfg.pose, features_src=feats)
                geos.append(g)
                per_target.append(dict(g.info, failed=False))
            except ClassicFailure as e:
                logger.info("classic pose failed for target %d: %s", i, e)
                geos.append(None)
                per_target.append(dict(e.info, failed=True, reason=e.reason, message=str(e)))
        R = torch.eye(3).repeat(n, 1, 1)
        t = torch.zeros(n, 3)
        scales: list[float | None] = [None] * n
        depth_targets: list[int] = []
        if geos[0] is not None:
            scales[0] = 1.0
            depth_targets.append(0)
        for i, g in enumerate(geos):
            if g is None:
                continue
            R[i] = g.R.float()
            if i > 0 and geos[0] is not None:
                s, n_common = _scale_to_first(geos[0], g, cfg.min_common_points)
                per_target[i]["num_common_points"] = n_common
                if s is not None:
                    scales[i] = s
                    depth_targets.append(i)
            t[i] = (g.t * (scales[i] if scales[i] is not None else 1.0)).float()
        time_pose = time.perf_counter() - t0
        depth = torch.zeros(H, W)
        info: dict = {"targets": per_target, "scales": scales, "depth_targets": depth_targets,
                      "time_pose_s": time_pose}
        if cfg.depth and depth_targets:
            t1 = time.perf_counter()
            z = geos[0].depth
            z = z[z > 0]
            if len(z) >= 8:
                lo, hi = np.percentile(z.numpy(), cfg.depth_percentiles)
                near, far = float(lo) / cfg.depth_margin, float(hi) * cfg.depth_margin
            else:
                near, far = None, None
            idx = torch.tensor(depth_targets)
            depth = plane_sweep_sgm(src, tgts[idx], Kd, R[idx].double(), t[idx].double(), min_depth=near,
                                    max_depth=far, config=cfg.sweep)
            info.update(depth_range=(near, far), time_depth_s=time.perf_counter() - t1,
                        depth_valid_fraction=float((depth > 0).float().mean()))
        failed = any(g is None for g in geos)
        if failed:
            info["failure"] = "; ".join(f"target {i}: {d.get('message', '')}"
                                        for i, d in enumerate(per_target) if d["failed"])
        return {"R": R, "t": t, "depth": depth.float(), "failed": failed, "info": info}
