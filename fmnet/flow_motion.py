"""The flow-motion network: coarse-to-fine flow with pose heads and epipolar cost volumes.

Per level ``l`` from 5 to 1 (``1 / 2**l`` of the input):

1. the coarser flow is upsampled (``x2``, vectors ``x2``); levels 5..3 (no pose yet) search a 9x9 window
   around it (``fmgeo.window_cost_volume``);
2. at a level below a pose head (levels 2 and 1 with the paper's ``pose_levels = (3, 2, 1)``), the previous
   level's pose (or a known pose) gives ``F = fmgeo.fundamental_from_pose(K_l, K_l, R, t)`` with ``K_l`` the
   intrinsics scaled to the level; the upsampled flow is regularised onto the epipolar lines
   (``fmgeo.regularize_flow``) and the cost volume is sampled along them (``fmgeo.epipolar_cost_volume``,
   ``(2 h_max + 1)(2 v_max + 1)`` samples). R comes from ``fmgeo.axis_angle_to_matrix``, so the gradient of the
   flow loss reaches the coarser pose heads through the sampling positions;
3. a dense flow estimator predicts a residual over the (regularised) upsampled flow;
4. at a pose level, a pose head regresses the relative pose from the estimator features and the
   correspondences ``[x, x + w]`` in calibrated coordinates (``K_l^-1``), so any camera works.

The source pyramid is computed once and shared by the ``N`` targets, which are processed as a batch of ``B*N``.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.profiler import record_function

import fmgeo
from fmnet.blocks import upsample_flow
from fmnet.config import FMDConfig
from fmnet.estimator import FlowEstimator
from fmnet.pose_head import PoseHead
from fmnet.pose_solver import EssentialPoseHead
from fmnet.pyramid import FeaturePyramid

__all__ = ["FlowMotionNet", "calibrated_correspondences", "MOTION_PRIORS", "check_motion_prior"]

# What a caller may know of the camera's motion (``FlowMotionNet.forward``'s ``motion_prior``, ``FMD.predict``):
# None, or "forward" (a camera that moves along its optical axis: a vehicle's, a walking person's front camera).
MOTION_PRIORS = (None, "forward")


def check_motion_prior(value: object, name: str = "motion_prior") -> None:
    """Raises ValueError naming ``name`` (the caller's argument or option) unless ``value`` is in
    :data:`MOTION_PRIORS`."""
    if value not in MOTION_PRIORS:
        raise ValueError(f"{name} must be one of {', '.join(map(str, MOTION_PRIORS))}, got {value!r}")


def calibrated_correspondences(flow: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Correspondences ``[x, x + w]`` in calibrated (normalised camera) coordinates.

    ``x_n = (K^-1 [x, 1])_xy`` from ``fmgeo.unproject_depth`` at unit depth; the flow is mapped by the linear
    part of ``K^-1`` (``K`` has the bottom row ``[0, 0, 1]``).

    Args:
        flow: ``(M, 2, h, w)`` flow in pixels of its resolution.
        K: ``(M, 3, 3)`` intrinsics of that resolution.

    Returns:
        ``(M, 4, h, w)``: ``[x_n, y_n, x_n + w_n, y_n + w_n]``.
    """
    M, _, h, w = flow.shape
    rays = fmgeo.unproject_depth(flow.new_ones(M, 1, h, w), K)[:, :2]
    A = torch.linalg.inv(K)[:, :2, :2]
    flow_n = torch.einsum("mij,mjhw->mihw", A, flow)
    return torch.cat([rays, rays + flow_n], dim=1)


class FlowMotionNet(nn.Module):
    """Flow-motion network of Wang & Shen (RA-L 2020), with the ``joint=False`` ablation.

    Args:
        config: the full :class:`~fmnet.config.FMDConfig` (uses ``config.flow`` and ``config.joint``).

    Attributes:
        pose_levels: levels with a pose head, coarse to fine (``(1,)`` when ``joint`` is False).
        epipolar_levels: levels whose cost volume is sampled along epipolar lines (empty when ``joint`` is False).
    """

    def __init__(self, config: FMDConfig | None = None) -> None:
        super().__init__()
        config = config or FMDConfig()
        cfg = config.flow
        self.config = config
        self.joint = config.joint
        self.pose_levels = config.pose_levels
        self.epipolar_levels = tuple(lv for lv in range(1, 5) if self.joint and lv + 1 in self.pose_levels)
        slope = cfg.leaky_slope
        self.pyramid = FeaturePyramid(cfg.pyramid_channels, slope)
        self.estimators = nn.ModuleDict()
        self.pose_heads = nn.ModuleDict()
        upfeat_in = 0
        for i, level in enumerate(range(5, 0, -1)):
            cost = self.cost_channels(level)
            upfeat_out = cfg.upfeat_channels if level > 1 else 0
            est = FlowEstimator(cost, cfg.pyramid_channels[level - 1], cfg.estimator_channels[i], upfeat_in,
                                upfeat_out, slope)
            self.estimators[str(level)] = est
            if level in self.pose_levels and cfg.pose_solver == "essential":
                coarse_eval = cfg.pose_eval_refine == "finest" and level != self.pose_levels[-1]
                self.pose_heads[str(level)] = EssentialPoseHead(est.out_channels, cfg.pose_feature_channels,
                                                                slope=slope, refine_steps=cfg.pose_refine_steps,
                                                                max_points=cfg.pose_max_points,
                                                                eval_refine_steps=0 if coarse_eval else None)
            elif level in self.pose_levels:
                self.pose_heads[str(level)] = PoseHead(est.out_channels, cfg.pose_feature_channels,
                                                       cfg.pose_conv_channels, cfg.pose_fc_channels, slope)
            upfeat_in = upfeat_out
        self.feature_channels = self.estimators["1"].out_channels

    def cost_channels(self, level: int) -> int:
        """Samples per pixel of the cost volume at ``level`` (81 for a 9x9 window, 45 / 21 at epipolar levels)."""
        cfg = self.config.flow
        if level in self.epipolar_levels:
            i = 5 - level
            return (2 * cfg.h_max[i] + 1) * (2 * cfg.v_max[i] + 1)
        return (2 * cfg.window_radius + 1) ** 2

    def forward(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                R_known: torch.Tensor | None = None, t_known: torch.Tensor | None = None,
                pose_known: torch.Tensor | None = None, motion_prior: str | None = None) -> dict:
        """Flow and pose of every target relative to the source (inputs are assumed checked by the caller).

        Args:
            source: ``(B, 3, H, W)`` in [0, 1], ``H, W`` multiples of 32.
            targets: ``(B, N, 3, H, W)``.
            K: ``(B, 3, 3)`` intrinsics of the input resolution (shared by source and targets).
            R_known: ``(B, N, 3, 3)`` known rotations, used where ``pose_known``.
            t_known: ``(B, N, 3)`` known translations, used where ``pose_known``.
            pose_known: ``(B, N)`` bool.
            motion_prior: None (default): every pose head solves from its own weighted 8-point; ``"forward"``:
                the first (coarsest) pose head's Sampson steps start from forward motion (``R = I``,
                ``t = (0, 0, -1)``) instead (:data:`MOTION_PRIORS`, ``FMD.predict``), the finer heads as usual.
                Essential pose heads only.

        Returns:
            dict with ``flows`` (5 tensors, level 5 -> 1, ``(B, N, 2, H / 2**l, W / 2**l)``), ``rotations`` and
            ``translations`` (one ``(B, N, 3)`` per pose level, coarse to fine: network outputs), ``R``
            ``(B, N, 3, 3)`` and ``t`` ``(B, N, 3)`` (level-1 pose with the known poses substituted) and
            ``features`` ``(B*N, C, H / 2, W / 2)`` (level-1 estimator features). With
            ``config.flow.pose_passes = K > 1`` the epipolar levels run ``K`` times, each further pass from the same
            coarser flow along the finest pose of the pass before; the outputs of those levels are the last pass's.
        """
        check_motion_prior(motion_prior)
        if motion_prior is not None and not isinstance(self.pose_heads[str(self.pose_levels[0])], EssentialPoseHead):
            raise ValueError(f"motion_prior={motion_prior!r} needs the essential pose solver "
                             f"(pose_solver = 'essential'), this network has {self.config.flow.pose_solver!r}")
        B, N = targets.shape[:2]
        M = B * N
        with record_function("fmd.pyramid"):
            f_src = self.pyramid(source - 0.5)
            f_tgt = self.pyramid(targets.flatten(0, 1) - 0.5)
        K_m = K.unsqueeze(1).expand(B, N, 3, 3).reshape(M, 3, 3)
        known = None
        if pose_known is not None and R_known is not None and t_known is not None:
            known = pose_known.reshape(M)
            R_known = R_known.reshape(M, 3, 3).to(source.dtype)
            t_known = t_known.reshape(M, 3).to(source.dtype)

        def used_pose(r: torch.Tensor, t: torch.Tensor,
                      R: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
            R = fmgeo.axis_angle_to_matrix(r) if R is None else R.to(r.dtype)
            if known is None:
                return R, t
            return (torch.where(known[:, None, None], R_known, R), torch.where(known[:, None], t_known, t))

        flows: dict[int, torch.Tensor] = {}
        rotations: dict[int, torch.Tensor] = {}
        translations: dict[int, torch.Tensor] = {}
        feats: torch.Tensor | None = None

        def run_level(level: int, flow: torch.Tensor | None, upfeat: torch.Tensor | None,
                      pose: tuple[torch.Tensor, torch.Tensor] | None):
            """One level: cost volume around the upsampled coarser flow (along the epipolar lines of ``pose``
            at an epipolar level), the flow estimator and, at a pose level, the pose head."""
            nonlocal feats
            fs = f_src[level - 1]
            fs = fs.unsqueeze(1).expand(B, N, *fs.shape[1:]).reshape(M, *fs.shape[1:])
            ft = f_tgt[level - 1]
            fs_c, ft_c = fs, ft  # features correlated by the cost volume
            if self.config.flow.normalize_features:
                scale = fs.shape[1] ** 0.5
                fs_c = fmgeo.normalize_features(fs, 1e-6, scale)
                ft_c = fmgeo.normalize_features(ft, 1e-6, scale)
            h, w = fs.shape[-2:]
            if flow is None:
                flow_init = fs.new_zeros(M, 2, h, w)
            else:
                flow_init = upsample_flow(flow)
            K_l = fmgeo.scale_intrinsics(K_m, 2.0 ** -level, 2.0 ** -level)
            if level in self.epipolar_levels:
                assert pose is not None
                with record_function(f"fmd.cost_volume.epipolar.l{level}"):
                    F_l = fmgeo.fundamental_from_pose(K_l, K_l, pose[0], pose[1])
                    if self.config.flow.project_flow:
                        flow_init = fmgeo.regularize_flow(flow_init, F_l)
                    i = 5 - level
                    cost = fmgeo.epipolar_cost_volume(fs_c, ft_c, flow_init, F_l, self.config.flow.h_max[i],
                                                      self.config.flow.v_max[i])
            else:
                with record_function(f"fmd.cost_volume.window.l{level}"):
                    cost = fmgeo.window_cost_volume(fs_c, ft_c, flow_init, self.config.flow.window_radius)
            with record_function("fmd.estimator"):
                flow, feats, upfeat = self.estimators[str(level)](cost, fs, flow_init, upfeat)
            flows[level] = flow.reshape(B, N, 2, h, w)
            if level in self.pose_levels:
                R_solved = None
                with record_function("fmd.pose_head"):
                    head = self.pose_heads[str(level)]
                    if isinstance(head, EssentialPoseHead):
                        init = None
                        if motion_prior == "forward" and level == self.pose_levels[0]:
                            init = (torch.eye(3, dtype=flow.dtype, device=flow.device).expand(M, 3, 3),
                                    flow.new_tensor([0.0, 0.0, -1.0]).expand(M, 3))
                        r, t, R_solved, _ = head(feats, flow, K_l, init)
                        r, t = r.to(flow.dtype), t.to(flow.dtype)
                    else:
                        coords = calibrated_correspondences(flow, K_l)
                        r, t = head(feats, coords)
                rotations[level] = r.reshape(B, N, 3)
                translations[level] = t.reshape(B, N, 3)
                pose = used_pose(r, t, R_solved)
            return flow, upfeat, pose

        flow: torch.Tensor | None = None
        upfeat: torch.Tensor | None = None
        pose: tuple[torch.Tensor, torch.Tensor] | None = None  # (R, t) used for sampling, (M, 3, 3), (M, 3)
        first_epipolar = max(self.epipolar_levels, default=0)
        resume: tuple[torch.Tensor | None, torch.Tensor | None] = (None, None)
        for level in range(5, 0, -1):
            if level == first_epipolar:
                resume = (flow, upfeat)
            flow, upfeat, pose = run_level(level, flow, upfeat, pose)
        # further passes: the epipolar levels again, from the same coarser flow, along the finest pose so far
        for _ in range(1, self.config.flow.pose_passes if first_epipolar else 1):
            flow, upfeat = resume
            for level in range(first_epipolar, 0, -1):
                flow, upfeat, pose = run_level(level, flow, upfeat, pose)
        assert pose is not None and feats is not None
        return {
            "flows": [flows[lv] for lv in range(5, 0, -1)],
            "rotations": [rotations[lv] for lv in self.pose_levels],
            "translations": [translations[lv] for lv in self.pose_levels],
            "R": pose[0].reshape(B, N, 3, 3),
            "t": pose[1].reshape(B, N, 3),
            "features": feats,
        }
