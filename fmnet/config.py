"""Frozen configurations of the flow-motion network, the depth network and their wrapper.

Defaults are the paper's (Wang & Shen, RA-L 2020); :meth:`FMDConfig.small` is a reduced preset (about half the
channel widths) that trains on a CPU. All levels are counted as in the paper: level ``l`` has ``1 / 2**l`` of the
input resolution, level 0 is the image, the flow-motion pyramid runs over levels 1..5 and tuples indexed by
level are written from level 5 (coarsest) to level 1 (finest).

Example:
    >>> cfg = FMDConfig.small()
    >>> FMDConfig.from_dict(cfg.to_dict()) == cfg
    True
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any

__all__ = ["FlowMotionConfig", "DepthConfig", "FMDConfig", "PRESETS"]

NUM_LEVELS = 5
POSE_SOLVERS = ("regression", "essential")
DEPTH_ANCHORS = ("none", "triangulation")


def _as_tuple(value: Any) -> Any:
    """Turns nested lists (from JSON) back into nested tuples."""
    if isinstance(value, (list, tuple)):
        return tuple(_as_tuple(v) for v in value)
    return value


@dataclass(frozen=True)
class FlowMotionConfig:
    """The flow-motion network (PWC-Net-like pyramid with pose heads and epipolar cost volumes).

    Attributes:
        pyramid_channels: output channels of pyramid levels 1..5 (finest first), paper ``16, 32, 64, 96, 128``.
        estimator_channels: widths of the five dense 3x3 convs of the flow estimator at levels 5, 4, 3, 2, 1.
        h_max: epipolar search half-range along the line at levels 5..1 (only levels with a pose prior use it).
        v_max: epipolar search half-range across the line at levels 5..1.
        window_radius: half-size of the square window searched at levels without a pose prior (9x9 = 81 samples).
        pose_levels: levels with a pose head (the coarser levels have too inaccurate a flow); finest last.
        pose_feature_channels: the 1x1 projection of the estimator features fed to a pose head.
        pose_conv_channels: stride-2 3x3 convs of a pose head.
        pose_fc_channels: fully connected layers after the global mean pool (the last feeds ``Linear(., 6)``).
        upfeat_channels: channels of the transposed-conv "up-features" passed from a level to the next finer.
        leaky_slope: negative slope of every LeakyReLU.
        normalize_features: L2-normalise the pyramid features per pixel (times sqrt(C)) before the cost
            volumes, so the correlation is a scaled cosine similarity. The paper correlates raw features
            (``False``); normalising gives a well-scaled matching signal from the first step, which makes short
            training runs converge much faster (the small preset turns it on).
        pose_solver: ``"regression"`` (the paper's pose heads) or ``"essential"``: at every pose level the pose
            is solved from that level's flow by a differentiable weighted 8-point essential solve with learned
            per-pixel confidences (:class:`fmnet.pose_solver.EssentialPoseHead`), so levels 2-1 sample along the
            epipolar lines of a pose computed from the correspondences rather than regressed.
        pose_refine_steps: with ``pose_solver = "essential"``, Gauss-Newton steps on the robust Sampson error after
            the 8-point solve at every pose level (``fmgeo.refine_pose_sampson``; no parameters, so it can be
            switched on for weights trained without it). 0 = the 8-point solution.
        pose_max_points: with ``pose_solver = "essential"``, solve each level's pose on at most about this many
            pixels (a regular stride; ``fmgeo.pose_from_flow(stride=)``), which bounds the solve's cost at large
            levels (default 4096: at 320x256 level 1 is solved on every third pixel, level 2 on every second; pose
            errors unchanged within noise on 7-Scenes, KITTI, TUM and held-out scenes, docs/performance.md); 0 =
            every pixel. Parameter-free, so it can be changed for trained weights.
        pose_eval_refine: with ``pose_solver = "essential"`` and ``pose_refine_steps > 0``, where the Gauss-Newton
            refinement runs in eval mode (``predict``, evaluation): ``"all"`` pose levels, as in training, or the
            ``"finest"`` only (the coarser levels keep the 8-point + IRLS pose; cheaper, docs/performance.md has
            the speed and accuracy). Training always refines at every pose level. Parameter-free.
        project_flow: at the epipolar levels, project the upsampled coarser flow onto the epipolar lines of the
            coarser pose (``fmgeo.regularize_flow``, the paper) before searching around it. With it, levels 2 and 1
            return the pose they are given (docs/experiments.md, "Where the pose is decided"); ``False`` searches the
            same lattice (along and across the lines' direction) around the unprojected flow, so the finer flow,
            and the pose solved from it, can leave a wrong coarser pose. Parameter-free (weights load either way;
            trained weights expect the setting they were trained with).
        pose_passes: passes over the epipolar levels (issue 21, item 2). 1 = the paper. With ``K > 1`` the
            epipolar levels (2 and 1 with ``pose_levels = (3, 2, 1)``) run again from the same level-3 flow, their
            cost volumes sampled along the epipolar lines of the previous pass's level-1 pose (solved from the
            finest flow) instead of the level-3 pose, so a pose the finer flow corrects can correct the search.
            Parameter-free (weights load either way); costs about one more pass of levels 2-1 each.
    """

    pyramid_channels: tuple[int, ...] = (16, 32, 64, 96, 128)
    estimator_channels: tuple[tuple[int, ...], ...] = (
        (128, 96, 64, 32, 32),
        (128, 96, 64, 32, 32),
        (128, 96, 64, 32, 32),
        (96, 64, 64, 32, 32),
        (64, 64, 64, 32, 32),
    )
    h_max: tuple[int, ...] = (4, 4, 4, 4, 3)
    v_max: tuple[int, ...] = (4, 4, 4, 2, 1)
    window_radius: int = 4
    pose_levels: tuple[int, ...] = (3, 2, 1)
    pose_feature_channels: int = 32
    pose_conv_channels: tuple[int, ...] = (64, 128, 256)
    pose_fc_channels: tuple[int, ...] = (256, 256)
    upfeat_channels: int = 2
    leaky_slope: float = 0.1
    normalize_features: bool = False
    pose_solver: str = "regression"
    pose_refine_steps: int = 0
    pose_max_points: int = 4096
    project_flow: bool = True
    pose_eval_refine: str = "all"
    pose_passes: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.pose_passes, bool) or not isinstance(self.pose_passes, int) or not 1 <= self.pose_passes <= 8:
            raise ValueError(f"FlowMotionConfig.pose_passes must be an int in 1..8, got {self.pose_passes!r}")
        if not isinstance(self.project_flow, bool):
            raise ValueError(f"FlowMotionConfig.project_flow must be a bool, got {self.project_flow!r}")
        if isinstance(self.pose_max_points, bool) or not isinstance(self.pose_max_points, int) or self.pose_max_points < 0:
            raise ValueError(f"FlowMotionConfig.pose_max_points must be an int >= 0, got {self.pose_max_points!r}")
        if not isinstance(self.pose_refine_steps, int) or self.pose_refine_steps < 0:
            raise ValueError(f"FlowMotionConfig.pose_refine_steps must be an int >= 0, got {self.pose_refine_steps!r}")
        if self.pose_eval_refine not in ("all", "finest"):
            raise ValueError("FlowMotionConfig.pose_eval_refine must be 'all' or 'finest', "
                             f"got {self.pose_eval_refine!r}")
        if self.pose_solver not in POSE_SOLVERS:
            raise ValueError(f"FlowMotionConfig.pose_solver must be one of {POSE_SOLVERS}, got {self.pose_solver!r}")
        for name in ("pyramid_channels", "estimator_channels", "h_max", "v_max"):
            if len(getattr(self, name)) != NUM_LEVELS:
                raise ValueError(f"FlowMotionConfig.{name} needs {NUM_LEVELS} entries (levels 5..1 or 1..5), "
                                 f"got {len(getattr(self, name))}")
        if any(len(w) != 5 for w in self.estimator_channels):
            raise ValueError("FlowMotionConfig.estimator_channels: every level needs five conv widths, "
                             f"got {self.estimator_channels}")
        levels = tuple(self.pose_levels)
        if not levels or any(lv not in (1, 2, 3, 4, 5) for lv in levels) or levels[-1] != 1 or \
                list(levels) != sorted(levels, reverse=True) or len(set(levels)) != len(levels):
            raise ValueError("FlowMotionConfig.pose_levels must be distinct levels in 5..1, coarse to fine, ending "
                             f"with level 1; got {levels}")
        if self.window_radius < 0 or min(self.h_max) < 0 or min(self.v_max) < 0:
            raise ValueError("FlowMotionConfig: search ranges must be >= 0")


@dataclass(frozen=True)
class DepthConfig:
    """The depth network: a per-pair encoder producing depth codes and a fusion decoder.

    The encoder takes, at the input resolution, the normalised triangulation layer (8 ch, or the directly
    triangulated depth, 1 ch, when ``FMDConfig.tri`` is False), the source image (3), the normalised flow (2) and
    the level-1 flow-estimator features projected by a 1x1 conv (``feature_channels``).

    Attributes:
        encoder_channels: channels of the stride-2 encoder stages (levels 1..5); their outputs are the depth codes
            that are mean-pooled over views.
        decoder_channels: channels of the fusion decoder at levels 4, 3, 2, 1.
        feature_channels: projection of the flow-motion features (authors: 32).
        image_channels: channels of the small source-image encoder feeding the decoder at levels 1..4.
        max_log_depth: log-depth (in units of the reference translation) is soft-clamped to
            ``[-max_log_depth, max_log_depth]`` so ``exp`` never overflows.
        max_tri_depth: the ``tri=False`` input (directly triangulated depth) is clipped to this value.
        anchor: ``"none"`` (the paper: the decoder outputs log-depth) or ``"triangulation"``: every pair's flow and
            pose are also triangulated directly (``fmgeo.triangulate_depth``); the encoder sees the triangulated
            log-depth, its validity and its parallax angle, and the decoder predicts a log-depth *residual* over
            the parallax-weighted mean of the views' triangulated log-depths (the image median where no view
            triangulates). Depth then follows the geometry and the translation's scale instead of a prior.
        anchor_min_parallax_deg: parallax below which a pixel's triangulation does not enter the anchor.
    """

    encoder_channels: tuple[int, ...] = (64, 128, 256, 512, 512)
    decoder_channels: tuple[int, ...] = (256, 128, 64, 32)
    feature_channels: int = 32
    image_channels: tuple[int, ...] = (16, 32, 64, 96)
    max_log_depth: float = 10.0
    max_tri_depth: float = 100.0
    leaky_slope: float = 0.1
    anchor: str = "none"
    anchor_min_parallax_deg: float = 0.25

    def __post_init__(self) -> None:
        if self.anchor not in DEPTH_ANCHORS:
            raise ValueError(f"DepthConfig.anchor must be one of {DEPTH_ANCHORS}, got {self.anchor!r}")
        if len(self.encoder_channels) != NUM_LEVELS:
            raise ValueError(f"DepthConfig.encoder_channels needs {NUM_LEVELS} entries, got "
                             f"{len(self.encoder_channels)}")
        if len(self.decoder_channels) != NUM_LEVELS - 1 or len(self.image_channels) != NUM_LEVELS - 1:
            raise ValueError("DepthConfig.decoder_channels and image_channels need 4 entries (levels 4..1 / 1..4)")
        if not self.max_log_depth > 0:
            raise ValueError(f"DepthConfig.max_log_depth must be > 0, got {self.max_log_depth}")


@dataclass(frozen=True)
class FMDConfig:
    """Flow-motion network + depth network.

    Attributes:
        flow: the flow-motion network.
        depth: the depth network.
        joint: True = joint flow and pose (pose heads at ``flow.pose_levels``, epipolar cost volumes at the levels
            below the first pose head). False = the ablation: a 9x9 window cost volume at every level and a single
            pose head fed the final (level-1) flow, no epipolar regularisation.
        tri: True = the depth network sees the triangulation layer; False = the ablation fed the directly
            triangulated depth (``fmgeo.triangulate_depth``, invalid = 0).
        preset: name of the preset this config came from (``"paper"``, ``"small"`` or ``"custom"``); informational.
    """

    flow: FlowMotionConfig = field(default_factory=FlowMotionConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    joint: bool = True
    tri: bool = True
    preset: str = "paper"

    @property
    def pose_levels(self) -> tuple[int, ...]:
        """Levels whose pose the network outputs, coarse to fine (``(1,)`` when ``joint`` is False)."""
        return tuple(self.flow.pose_levels) if self.joint else (1,)

    @classmethod
    def paper(cls, **overrides: Any) -> FMDConfig:
        """The paper's widths (same as ``FMDConfig()``); keyword overrides for ``joint``/``tri``."""
        return cls(preset="paper", **overrides)

    @classmethod
    def small(cls, **overrides: Any) -> FMDConfig:
        """About half the channel widths of the paper in the pyramid, estimators, pose heads and depth net.

        The preset of the shipped weights: trainable on a 2-core CPU at 256x192.
        """
        flow = FlowMotionConfig(
            pyramid_channels=(8, 16, 32, 48, 64),
            estimator_channels=(
                (64, 48, 32, 16, 16),
                (64, 48, 32, 16, 16),
                (64, 48, 32, 16, 16),
                (48, 32, 32, 16, 16),
                (32, 32, 32, 16, 16),
            ),
            pose_feature_channels=16,
            pose_conv_channels=(32, 64, 128),
            pose_fc_channels=(128, 128),
            normalize_features=True,
        )
        depth = DepthConfig(
            encoder_channels=(32, 64, 128, 256, 256),
            decoder_channels=(128, 64, 32, 16),
            feature_channels=16,
            image_channels=(8, 16, 32, 48),
        )
        return cls(flow=flow, depth=depth, preset="small", **overrides)

    def replace(self, **changes: Any) -> FMDConfig:
        """A copy with some top-level fields changed (configs are frozen)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-serialisable nested dict (tuples become lists)."""
        return _to_plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FMDConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError naming them, missing keys take defaults."""
        if not isinstance(d, dict):
            raise ValueError(f"FMDConfig.from_dict: expected a dict, got {type(d).__name__}")
        top = _check_keys(cls, d, "config")
        if "flow" in top:
            top["flow"] = FlowMotionConfig(**_check_keys(FlowMotionConfig, top["flow"], "config['flow']"))
        if "depth" in top:
            top["depth"] = DepthConfig(**_check_keys(DepthConfig, top["depth"], "config['depth']"))
        return cls(**top)


def _to_plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    return value


def _check_keys(klass: type, d: Any, where: str) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a dict, got {type(d).__name__}")
    names = {f.name for f in fields(klass)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown} (known: {sorted(names)})")
    return {k: _as_tuple(v) for k, v in d.items()}


PRESETS = {"paper": FMDConfig.paper, "small": FMDConfig.small}
