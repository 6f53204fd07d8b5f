"""The training configuration: a typed, validated schema read from TOML, with ``section.key=value`` overrides.

A config file has the sections ``[model]``, ``[data]``, ``[val]``, ``[augment]``, ``[optim]``, ``[log]`` and
one ``[[stages]]`` table per training stage (run in order), plus top-level ``seed``, ``threads`` and
``export_to``. Every key
has a default (see the dataclasses below), so a file only lists what it changes; unknown keys and wrong types
are errors naming the key. Overrides such as ``optim.lr=1e-4`` or ``stages.0.steps=200`` (index or stage name:
``stages.flow.steps=200``) are typed by the schema.

Example:
    >>> cfg = config_from_dict({"stages": [{"name": "flow", "steps": 10}]})
    >>> apply_overrides(cfg, ["optim.batch_size=2", "stages.flow.lr=1e-3"]).stages[0].lr
    0.001
"""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from fmnet.data.factory import DATASET_FORMATS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "ConfigError",
    "ModelSection",
    "DataSection",
    "ValSection",
    "AugmentSection",
    "OptimSection",
    "LogSection",
    "StageConfig",
    "stage_optim_section",
    "TrainConfig",
    "STAGES",
    "parse_size",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "apply_overrides",
    "packaged_configs",
    "resolve_config_path",
]

STAGES = ("flow", "depth", "fusion", "joint")
SCHEDULES = ("constant", "cosine", "step")
FORMATS = DATASET_FORMATS


class ConfigError(ValueError):
    """A training configuration that cannot be used; the message names the key and the problem."""


def parse_size(value: Any, name: str = "size") -> tuple[int, int]:
    """``"320x256"`` or ``(320, 256)`` -> ``(W, H)``.

    Raises:
        ConfigError: when the value is not two positive integers.
    """
    if isinstance(value, str):
        parts = value.lower().split("x")
        if len(parts) == 2 and all(p.strip().isdigit() for p in parts):
            w, h = (int(p) for p in parts)
            if w > 0 and h > 0:
                return w, h
    elif isinstance(value, (list, tuple)) and len(value) == 2 and all(isinstance(v, int) for v in value):
        if value[0] > 0 and value[1] > 0:
            return int(value[0]), int(value[1])
    raise ConfigError(f"{name}: expected a size 'WxH' such as '320x256', got {value!r}")


@dataclass(frozen=True)
class ModelSection:
    """Which network to train.

    Attributes:
        preset: ``"small"`` (CPU-trainable widths) or ``"paper"`` (the paper's widths); see ``fmnet.FMDConfig``.
        joint: joint flow and pose estimation (False = the window-cost-volume ablation).
        tri: triangulation layer input to the depth net (False = directly triangulated depth ablation).
        init: optional checkpoint (``FMD.save`` file or a training checkpoint) whose weights start the run. Its
            config must match the run's except for settings without parameters
            (``fmnet.checkpoint.PARAMETER_FREE_FIELDS``: the run's are used, the differences logged).
        pose_solver: ``"regression"`` (the paper's pose heads) or ``"essential"`` (poses solved from the flow with
            learned confidences); see ``fmnet.config.FlowMotionConfig``.
        depth_anchor: ``"none"`` (the paper) or ``"triangulation"`` (depth as a residual over the triangulated
            flow); see ``fmnet.config.DepthConfig``.
        init_partial: with ``init``, warm-start a network whose config differs from the checkpoint's: tensors of
            the same shape are copied, conv inputs that grew get the old weights in their first channels and zeros
            in the new ones, everything else keeps its fresh initialisation (logged). False = strict keys.
        pose_refine_steps: Gauss-Newton steps of the Sampson refinement after the essential pose solver
            (``fmnet.config.FlowMotionConfig.pose_refine_steps``; no parameters, trained through). 0 = off.
        project_flow: project the upsampled flow onto the epipolar lines at levels 2 and 1 (the paper, True) or
            search around it unprojected (``fmnet.config.FlowMotionConfig.project_flow``).
        pose_passes: passes over the epipolar levels (``fmnet.config.FlowMotionConfig.pose_passes``; no
            parameters, trained through). 1 = the paper.
        h_max, v_max: the epipolar search half ranges along / across the lines at levels 5..1
            (``fmnet.config.FlowMotionConfig``); empty = the preset's. With ``init`` from weights with narrower
            ranges, the weights are widened so that the network computes what it did before
            (:func:`fmnet.train.widen.widen_search_state`: the new cost samples' weights start at zero).
    """

    preset: str = "small"
    joint: bool = True
    tri: bool = True
    init: str = ""
    pose_solver: str = "regression"
    depth_anchor: str = "none"
    init_partial: bool = False
    pose_refine_steps: int = 0
    project_flow: bool = True
    pose_passes: int = 1
    h_max: tuple = ()
    v_max: tuple = ()


@dataclass(frozen=True)
class DataSection:
    """The training data: any ``fmnet.data.make_dataset`` format.

    Attributes:
        format: one of ``gta``, ``demon``, ``tum``, ``7scenes``, ``scannet``, ``colmap``, ``synthetic``.
        path: dataset root (unused and may be empty for ``synthetic``, which renders scenes on the fly).
        size: network input size ``"WxH"`` (multiples of 32).
        num_workers: DataLoader worker processes (the synthetic scenes are rendered in them).
        options: extra keyword arguments for ``make_dataset`` (e.g. ``seed``, ``length`` for ``synthetic``).
    """

    format: str = "synthetic"
    path: str = ""
    size: str = "256x192"
    num_workers: int = 1
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ValSection:
    """The validation split, evaluated every ``every`` steps with the DeMoN protocol.

    Attributes:
        format: loader format (as ``data.format``); ``synthetic`` with other seeds by default.
        path: dataset root (unused for ``synthetic``).
        samples: number of validation samples (the first ones of the split).
        every: validate every this many steps (and at the end of every stage); 0 = only at stage ends.
        options: extra ``make_dataset`` keyword arguments (e.g. another ``seed``).
        extra: further validation sets evaluated at the same steps and logged to ``val_<name>.csv`` (and
            TensorBoard) but not used to choose checkpoints, e.g. the real sets of the generalisation
            validation: a table ``{name, format, path, samples, options, size}`` each (TOML ``[[val.extra]]``;
            ``size`` ``"WxH"`` defaults to ``data.size``).
    """

    format: str = "synthetic"
    path: str = ""
    samples: int = 16
    every: int = 500
    options: dict = field(default_factory=dict)
    extra: tuple = ()


@dataclass(frozen=True)
class AugmentSection:
    """Photometric augmentation of the training images (applied per image, deterministic per step).

    Attributes:
        enabled: switch.
        brightness: additive brightness offset drawn from ``U(-b, b)``.
        contrast: contrast factor drawn from ``U(1 - c, 1 + c)``.
        gamma: gamma drawn from ``U(1 - g, 1 + g)``.
        noise: std of additive Gaussian pixel noise.
    """

    enabled: bool = True
    brightness: float = 0.1
    contrast: float = 0.2
    gamma: float = 0.1
    noise: float = 0.01


@dataclass(frozen=True)
class OptimSection:
    """Optimiser and per-step settings shared by all stages (a stage may override ``lr`` and ``batch_size``).

    Attributes:
        batch_size: samples per step and process.
        lr: Adam learning rate.
        betas: Adam betas.
        weight_decay: Adam weight decay.
        grad_clip: clip the gradient norm to this value (0 = off).
        amp: ``"none"``, ``"auto"``, ``"bf16"`` or ``"fp16"``: the training forward under ``torch.autocast``.
            ``"bf16"`` applies on the CPU (faster where it has AMX units: a training step in 0.72-0.87x the
            fp32 time; AVX-512-BF16 without AMX: 0.67x, docs/performance.md; emulated elsewhere, with a warning:
            9.7x *slower* on an AVX2-only CPU) and on CUDA; ``"auto"`` is bf16 where the device runs it natively
            (AMX or AVX-512-BF16 CPU, CUDA with bf16) and
            ``"none"`` elsewhere (``fmnet.train.resolve_amp``); ``"fp16"`` on CUDA only, with the GradScaler (on a
            CPU it trains in fp32, with a warning). The geometry stays float32
            (fmgeo/_amp.py) and the losses are computed in float32; validation runs in fp32.
        known_pose_prob: share of targets whose ground-truth pose (plus noise) is given to the network.
        pose_noise_rot_deg: std of the rotation noise (degrees) added to known poses.
        pose_noise_trans_deg: std of the translation direction noise (degrees) added to known poses.
        flow_weight, motion_weight, depth_weight, gradient_weight: loss weights.
        photometric_weight, smoothness_weight: weights of the self-supervised SSIM + L1 photometric and edge-aware
            smoothness terms (``fmnet.train.objective.self_supervised_terms``); 0 = off (the default).
        derotate_prob: share of the training targets (with a pose) warped by their own rotation, as a second
            ``predict`` pass sees them after derotating by its first pass (``fmnet.train.derotate_targets``: the
            pose, flow and flow validity follow the warp); 0 = off (the default; no random draws then, so runs
            without it keep their streams).
        derotate_noise_deg: std of the rotation error (degrees, random axis) of the rotation the targets are
            derotated by, standing for the first pass's error.
    """

    batch_size: int = 4
    lr: float = 1e-4
    betas: tuple = (0.9, 0.999)
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    amp: str = "none"
    known_pose_prob: float = 0.25
    pose_noise_rot_deg: float = 1.0
    pose_noise_trans_deg: float = 3.0
    flow_weight: float = 1.0
    motion_weight: float = 1.0
    depth_weight: float = 1.0
    gradient_weight: float = 1.0
    photometric_weight: float = 0.0
    smoothness_weight: float = 0.0
    derotate_prob: float = 0.0
    derotate_noise_deg: float = 2.0


@dataclass(frozen=True)
class LogSection:
    """Logging and checkpointing.

    Attributes:
        every: write the CSV/TensorBoard training scalars every this many steps.
        image_every: write a PNG panel (source / flow / depth / error) every this many steps (0 = off).
        checkpoint_every: write ``checkpoints/last.pt`` every this many steps (and always at the end).
        keep_every: also keep the weights every this many steps as ``checkpoints/step_NNNNNNN.pt`` (an
            ``FMD.save`` file, float16; 0 = off, the default), e.g. to average the last ones
            (``fmnet.train.average_weights``).
        tensorboard: also write TensorBoard event files.
    """

    every: int = 10
    image_every: int = 500
    checkpoint_every: int = 200
    keep_every: int = 0
    tensorboard: bool = True


@dataclass(frozen=True)
class StageConfig:
    """One training stage.

    Attributes:
        name: ``flow`` (flow + motion losses, depth net not run), ``depth`` (flow-motion net frozen, depth +
            gradient losses on pairs), ``fusion`` (as ``depth`` on groups of ``min_views..max_views`` views) or
            ``joint`` (everything trained with all losses).
        steps: optimiser steps of this stage.
        lr: learning rate (0 = ``optim.lr``).
        batch_size: samples per step (0 = ``optim.batch_size``).
        schedule: ``constant``, ``cosine`` (to ``min_lr_ratio * lr``) or ``step`` (x``gamma`` every
            ``step_every`` steps), each after ``warmup`` linear warm-up steps.
        warmup: linear warm-up steps.
        min_lr_ratio: final LR of the cosine schedule as a share of ``lr``.
        step_every: period of the step schedule.
        gamma: factor of the step schedule.
        min_views: fewest views (source + targets) of a group; 2 = a pair.
        max_views: most views of a group; the number of targets is drawn per batch in ``[min-1, max-1]``.
        mix_views: draw the number of targets per sample instead of per batch (padded, with ``view_mask``).
        val_metric: validation metric that picks the best checkpoint of this stage (lower is better); empty =
            ``epe`` for ``flow``, ``l1_rel`` for the others.
        known_pose_prob: share of targets given their ground-truth pose (plus noise) in this stage; negative =
            ``optim.known_pose_prob``. A high share early in the ``flow`` stage keeps the epipolar levels sampling
            along the right lines while the pose heads are still untrained.
        pose_noise_rot_deg, pose_noise_trans_deg: noise of the known poses in this stage (degrees); negative =
            ``optim.pose_noise_*_deg``. A large translation noise in the ``flow`` stage trains the epipolar levels
            to correct a wrong coarser pose instead of following it (docs/experiments.md, run 9).
    """

    name: str = "flow"
    steps: int = 1000
    lr: float = 0.0
    batch_size: int = 0
    schedule: str = "cosine"
    warmup: int = 0
    min_lr_ratio: float = 0.05
    step_every: int = 1000
    gamma: float = 0.5
    min_views: int = 2
    max_views: int = 2
    mix_views: bool = False
    val_metric: str = ""
    known_pose_prob: float = -1.0
    pose_noise_rot_deg: float = -1.0
    pose_noise_trans_deg: float = -1.0


def stage_optim_section(optim: "OptimSection", stage: StageConfig) -> "OptimSection":
    """``optim`` with the stage's overrides (``known_pose_prob``, ``pose_noise_*_deg`` where not negative)."""
    names = ("known_pose_prob", "pose_noise_rot_deg", "pose_noise_trans_deg")
    changes = {name: getattr(stage, name) for name in names if getattr(stage, name) >= 0}
    return dataclasses.replace(optim, **changes) if changes else optim


@dataclass(frozen=True)
class TrainConfig:
    """The whole training run.

    Attributes:
        seed: seed of the model initialisation, the data order, the augmentation and the known-pose draws.
        threads: torch intra-op threads of each training process (0 = torch's default). On a shared CPU, 1 is
            much faster than oversubscribed threads that spin-wait for each other.
        export_to: when set, the final checkpoint (best of the last stage) is exported there at the end
            (fp16 ``FMD.save`` file plus a ``.json`` record and the training-curve CSVs).
        budget_minutes: stop after this many CPU-minutes of the training process (``time.process_time``, all
            its threads; DataLoader workers are separate processes, so equal-budget studies use
            ``data.num_workers = 0`` to count the data generation too); 0 = no limit. The run validates, saves and
            stops at the first step past the budget; the CPU time is kept across ``--resume``.
        model, data, val, augment, optim, log: the sections above.
        stages: the stages, run in order.
    """

    seed: int = 0
    threads: int = 0
    export_to: str = ""
    budget_minutes: float = 0.0
    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    val: ValSection = field(default_factory=ValSection)
    augment: AugmentSection = field(default_factory=AugmentSection)
    optim: OptimSection = field(default_factory=OptimSection)
    log: LogSection = field(default_factory=LogSection)
    stages: tuple = (StageConfig(),)

    @property
    def size(self) -> tuple[int, int]:
        """Network input size ``(W, H)``."""
        return parse_size(self.data.size, "data.size")

    def stage_lr(self, stage: StageConfig) -> float:
        """Learning rate of a stage (its own or ``optim.lr``)."""
        return stage.lr if stage.lr > 0 else self.optim.lr

    def stage_batch_size(self, stage: StageConfig) -> int:
        """Batch size of a stage (its own or ``optim.batch_size``)."""
        return stage.batch_size if stage.batch_size > 0 else self.optim.batch_size

    @property
    def total_steps(self) -> int:
        """Steps of all stages together."""
        return sum(s.steps for s in self.stages)


_SECTIONS = {"model": ModelSection, "data": DataSection, "val": ValSection, "augment": AugmentSection,
             "optim": OptimSection, "log": LogSection}


def _type_name(tp: Any) -> str:
    return {int: "int", float: "float", bool: "bool", str: "str", dict: "table", tuple: "array"}.get(tp, str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Checks (and where lossless converts) a TOML value against a schema type."""
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is dict:
        if isinstance(value, dict):
            return dict(value)
    elif tp is tuple:
        if isinstance(value, (list, tuple)):
            return tuple(value)
    got = type(value).__name__
    raise ConfigError(f"{key}: expected {_type_name(tp)}, got {got} {value!r}")


def _section_from_dict(klass: type, d: Any, prefix: str) -> Any:
    if not isinstance(d, dict):
        raise ConfigError(f"{prefix}: expected a table, got {type(d).__name__} {d!r}")
    hints = typing.get_type_hints(klass)
    known = {f.name for f in fields(klass)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"unknown key{'s' if len(unknown) > 1 else ''} "
                          f"{', '.join(prefix + '.' + k for k in unknown)} (known in [{prefix}]: "
                          f"{', '.join(sorted(known))})")
    return klass(**{k: _coerce(v, hints[k], f"{prefix}.{k}") for k, v in d.items()})


def _check_values(cfg: TrainConfig) -> None:
    """Value checks that need no data (ranges, names)."""
    def need(cond: bool, msg: str) -> None:
        if not cond:
            raise ConfigError(msg)

    need(cfg.threads >= 0, f"threads must be >= 0, got {cfg.threads}")
    need(cfg.model.preset in ("small", "paper"), f"model.preset: expected 'small' or 'paper', got "
                                                 f"{cfg.model.preset!r}")
    need(cfg.model.pose_refine_steps >= 0,
         f"model.pose_refine_steps must be >= 0, got {cfg.model.pose_refine_steps}")
    need(cfg.model.pose_refine_steps == 0 or cfg.model.pose_solver == "essential",
         "model.pose_refine_steps needs model.pose_solver = 'essential'")
    need(isinstance(cfg.model.pose_passes, int) and not isinstance(cfg.model.pose_passes, bool)
         and 1 <= cfg.model.pose_passes <= 8, f"model.pose_passes must be an int in 1..8, got {cfg.model.pose_passes!r}")
    for name in ("h_max", "v_max"):
        rng = getattr(cfg.model, name)
        need(rng == () or (len(rng) == 5 and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0
                                                 for v in rng)),
             f"model.{name}: expected 5 ints >= 0 (levels 5..1) or nothing, got {list(rng)!r}")
    need(cfg.model.pose_solver in ("regression", "essential"),
         f"model.pose_solver: expected 'regression' or 'essential', got {cfg.model.pose_solver!r}")
    need(cfg.model.depth_anchor in ("none", "triangulation"),
         f"model.depth_anchor: expected 'none' or 'triangulation', got {cfg.model.depth_anchor!r}")
    w, h = cfg.size
    need(w % 32 == 0 and h % 32 == 0, f"data.size: width and height must be multiples of 32, got {w}x{h}")
    need(cfg.data.format in FORMATS, f"data.format: expected one of {', '.join(FORMATS)}, got {cfg.data.format!r}")
    need(cfg.val.format in FORMATS, f"val.format: expected one of {', '.join(FORMATS)}, got {cfg.val.format!r}")
    need(cfg.data.num_workers >= 0, f"data.num_workers must be >= 0, got {cfg.data.num_workers}")
    need(cfg.val.samples >= 0, f"val.samples must be >= 0, got {cfg.val.samples}")
    need(cfg.val.every >= 0, f"val.every must be >= 0, got {cfg.val.every}")
    need(cfg.budget_minutes >= 0, f"budget_minutes must be >= 0 (0 = no limit), got {cfg.budget_minutes}")
    names = set()
    for i, e in enumerate(cfg.val.extra):
        key = f"val.extra.{i}"
        need(isinstance(e, dict), f"{key}: expected a table {{name, format, path, samples, options}}, got {e!r}")
        bad = sorted(set(e) - {"name", "format", "path", "samples", "options", "size"})
        need(not bad, f"{key}: unknown keys {bad} (known: name, format, path, samples, options, size)")
        if "size" in e:
            ew, eh = parse_size(e["size"], f"{key}.size")
            need(ew % 32 == 0 and eh % 32 == 0, f"{key}.size: width and height must be multiples of 32, got {ew}x{eh}")
        name = e.get("name", "")
        need(isinstance(name, str) and name.replace("_", "").replace("-", "").isalnum() and name not in names,
             f"{key}.name: expected a unique name of letters, digits, '-' and '_', got {name!r}")
        names.add(name)
        need(e.get("format") in FORMATS, f"{key}.format: expected one of {', '.join(FORMATS)}, got "
                                         f"{e.get('format')!r}")
        need(isinstance(e.get("path", ""), str), f"{key}.path: expected a string")
        n = e.get("samples", 8)
        need(isinstance(n, int) and not isinstance(n, bool) and n >= 1, f"{key}.samples must be an int >= 1")
        need(isinstance(e.get("options", {}), dict), f"{key}.options: expected a table")
    o = cfg.optim
    need(o.batch_size >= 1, f"optim.batch_size must be >= 1, got {o.batch_size}")
    need(o.lr > 0, f"optim.lr must be > 0, got {o.lr}")
    need(len(o.betas) == 2 and all(isinstance(b, (int, float)) and 0 <= b < 1 for b in o.betas),
         f"optim.betas: expected two numbers in [0, 1), got {list(o.betas)}")
    need(o.amp in ("none", "auto", "bf16", "fp16"),
         f"optim.amp: expected 'none', 'auto', 'bf16' or 'fp16', got {o.amp!r}")
    need(0.0 <= o.known_pose_prob <= 1.0, f"optim.known_pose_prob must be in [0, 1], got {o.known_pose_prob}")
    need(o.grad_clip >= 0, f"optim.grad_clip must be >= 0, got {o.grad_clip}")
    need(o.photometric_weight >= 0 and o.smoothness_weight >= 0,
         f"optim.photometric_weight / smoothness_weight must be >= 0, got {o.photometric_weight} / "
         f"{o.smoothness_weight}")
    need(o.pose_noise_rot_deg >= 0 and o.pose_noise_trans_deg >= 0, "optim.pose_noise_*_deg must be >= 0")
    need(0.0 <= o.derotate_prob <= 1.0, f"optim.derotate_prob must be in [0, 1], got {o.derotate_prob}")
    need(o.derotate_noise_deg >= 0, f"optim.derotate_noise_deg must be >= 0, got {o.derotate_noise_deg}")
    for name in ("every", "image_every", "checkpoint_every", "keep_every"):
        need(getattr(cfg.log, name) >= 0, f"log.{name} must be >= 0, got {getattr(cfg.log, name)}")
    need(cfg.log.every >= 1, f"log.every must be >= 1, got {cfg.log.every}")
    need(len(cfg.stages) >= 1, "stages: at least one [[stages]] table is needed")
    for i, s in enumerate(cfg.stages):
        key = f"stages.{i}"
        need(s.name in STAGES, f"{key}.name: expected one of {', '.join(STAGES)}, got {s.name!r}")
        need(s.steps >= 1, f"{key}.steps must be >= 1, got {s.steps}")
        need(s.known_pose_prob <= 1.0, f"{key}.known_pose_prob must be <= 1 (negative = optim's), got "
             f"{s.known_pose_prob}")
        for name in ("pose_noise_rot_deg", "pose_noise_trans_deg"):
            v = getattr(s, name)
            need(math.isfinite(v) and v <= 180.0, f"{key}.{name} must be <= 180 degrees (negative = optim's), "
                 f"got {v}")
        need(s.lr >= 0 and s.batch_size >= 0, f"{key}: lr and batch_size must be >= 0")
        need(s.schedule in SCHEDULES, f"{key}.schedule: expected one of {', '.join(SCHEDULES)}, got {s.schedule!r}")
        need(0 <= s.warmup <= s.steps, f"{key}.warmup must be in [0, steps={s.steps}], got {s.warmup}")
        need(0 <= s.min_lr_ratio <= 1, f"{key}.min_lr_ratio must be in [0, 1], got {s.min_lr_ratio}")
        need(s.step_every >= 1 and 0 < s.gamma <= 1, f"{key}: step_every must be >= 1 and gamma in (0, 1]")
        need(2 <= s.min_views <= s.max_views, f"{key}: need 2 <= min_views <= max_views, got "
                                              f"{s.min_views}..{s.max_views}")
        need(s.max_views <= 9, f"{key}.max_views must be <= 9, got {s.max_views}")
        if s.name in ("flow", "depth"):
            need(s.max_views == 2, f"{key}: the {s.name} stage trains on pairs, so max_views must be 2 "
                                   f"(got {s.max_views}); use a 'fusion' stage for groups")
        need(s.val_metric in ("", "epe", "rot_deg", "trans_deg", "l1_inv", "sc_inv", "l1_rel"),
             f"{key}.val_metric: unknown metric {s.val_metric!r}")
        if s.name == "flow":
            need(s.val_metric not in ("l1_inv", "sc_inv", "l1_rel"),
                 f"{key}.val_metric: the flow stage has no depth, so {s.val_metric!r} cannot pick its best")


def config_from_dict(d: dict[str, Any]) -> TrainConfig:
    """Builds and validates a :class:`TrainConfig` from a nested dict (a parsed TOML file).

    Raises:
        ConfigError: unknown key, wrong type or out-of-range value (the message names the key).
    """
    if not isinstance(d, dict):
        raise ConfigError(f"config: expected a table, got {type(d).__name__}")
    top_known = {"seed", "threads", "export_to", "budget_minutes", "stages", *_SECTIONS}
    unknown = sorted(set(d) - top_known)
    if unknown:
        raise ConfigError(f"unknown top-level key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
                          f"(known: {', '.join(sorted(top_known))})")
    kw: dict[str, Any] = {}
    if "seed" in d:
        kw["seed"] = _coerce(d["seed"], int, "seed")
    if "threads" in d:
        kw["threads"] = _coerce(d["threads"], int, "threads")
    if "export_to" in d:
        kw["export_to"] = _coerce(d["export_to"], str, "export_to")
    if "budget_minutes" in d:
        kw["budget_minutes"] = _coerce(d["budget_minutes"], float, "budget_minutes")
    for name, klass in _SECTIONS.items():
        if name in d:
            kw[name] = _section_from_dict(klass, d[name], name)
    if "stages" in d:
        stages = d["stages"]
        if not isinstance(stages, (list, tuple)):
            raise ConfigError(f"stages: expected an array of tables ([[stages]]), got {type(stages).__name__}")
        kw["stages"] = tuple(_section_from_dict(StageConfig, s, f"stages.{i}") for i, s in enumerate(stages))
    cfg = TrainConfig(**kw)
    _check_values(cfg)
    return cfg


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """Plain nested dict (TOML/JSON-serialisable) that :func:`config_from_dict` turns back into ``cfg``."""
    def plain(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(dataclasses.asdict(cfg))


def packaged_configs() -> dict[str, Path]:
    """The training configs installed with fmnet (``fmnet/configs/*.toml``): name -> file."""
    folder = Path(__file__).resolve().parent.parent / "configs"
    return {p.stem: p for p in sorted(folder.glob("*.toml"))}


def resolve_config_path(path: str | Path) -> Path:
    """A config file: an existing path, else the name of a packaged config (``cpu_small`` or ``cpu_small.toml``).

    Raises:
        FileNotFoundError: neither a file nor a packaged config's name (the message lists the packaged ones).
    """
    p = Path(path)
    if p.is_file():
        return p
    packaged = packaged_configs()
    name = p.name[:-5] if p.name.endswith(".toml") else p.name
    if p.parent == Path(".") and name in packaged:
        return packaged[name]
    raise FileNotFoundError(f"config: file not found: {p} (nor a packaged config; those are: "
                            f"{', '.join(packaged) or 'none'})")


def load_config(path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()) -> TrainConfig:
    """Reads a TOML config (``None`` = all defaults) and applies ``key=value`` overrides.

    Args:
        path: a TOML file, or the name of a config installed with fmnet (``"cpu_small"``; see
            :func:`packaged_configs`), or None.
        overrides: ``key=value`` strings (``--set``).

    Raises:
        FileNotFoundError: the file does not exist and is not a packaged config's name.
        ConfigError: the TOML cannot be parsed or fails validation.
    """
    data: dict[str, Any] = {}
    if path is not None:
        p = resolve_config_path(path)
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config: {p} is not valid TOML: {exc}") from None
    cfg = config_from_dict(data)
    return apply_overrides(cfg, overrides) if overrides else cfg


def _parse_scalar(text: str, tp: Any, key: str) -> Any:
    """An override's text -> the schema type of its key."""
    s = text.strip()
    if tp is bool:
        low = s.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{key}: expected bool (true/false), got {text!r}")
    if tp is int:
        try:
            return int(s)
        except ValueError:
            raise ConfigError(f"{key}: expected int, got {text!r}") from None
    if tp is float:
        try:
            return float(s)
        except ValueError:
            raise ConfigError(f"{key}: expected float, got {text!r}") from None
    if tp is str:
        return s[1:-1] if len(s) >= 2 and s[0] == s[-1] and s[0] in "'\"" else s
    # arrays, tables and untyped option values: parse the value as TOML (an option that is no TOML is a string)
    try:
        return tomllib.loads(f"v = {s}")["v"]
    except tomllib.TOMLDecodeError:
        if tp is None:
            return s
        raise ConfigError(f"{key}: expected {_type_name(tp)} in TOML syntax, got {text!r}") from None


def apply_overrides(cfg: TrainConfig, overrides: list[str] | tuple[str, ...]) -> TrainConfig:
    """Returns ``cfg`` with ``key=value`` overrides applied, values typed by the schema.

    Keys are ``section.key`` (``optim.lr=1e-4``), ``seed=3``, ``data.options.seed=7`` (a key inside an options
    table, value parsed as TOML) or ``stages.I.key`` with ``I`` a stage index or name (``stages.flow.steps=50``).

    Raises:
        ConfigError: malformed override, unknown key or a value of the wrong type.
    """
    d = config_to_dict(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE such as optim.lr=1e-4")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        if len(parts) == 1:
            if parts[0] not in ("seed", "threads", "export_to", "budget_minutes"):
                raise ConfigError(f"override {key!r}: unknown key (top-level keys: seed, threads, export_to, "
                                  f"budget_minutes; else use section.key)")
            tp = {"export_to": str, "budget_minutes": float}.get(parts[0], int)
            d[parts[0]] = _parse_scalar(text, tp, key)
            continue
        head = parts[0]
        if head == "stages":
            if len(parts) != 3:
                raise ConfigError(f"override {key!r}: expected stages.INDEX_OR_NAME.key")
            sel, sub = parts[1], parts[2]
            if sel.isdigit():
                idx = [int(sel)] if int(sel) < len(d["stages"]) else []
            else:
                idx = [i for i, s in enumerate(d["stages"]) if s["name"] == sel]
            if not idx:
                raise ConfigError(f"override {key!r}: no stage {sel!r} (stages: "
                                  f"{', '.join(s['name'] for s in d['stages'])})")
            hints = typing.get_type_hints(StageConfig)
            if sub not in hints:
                raise ConfigError(f"override {key!r}: unknown stage key {sub!r} (known: {', '.join(sorted(hints))})")
            for i in idx:
                d["stages"][i][sub] = _parse_scalar(text, hints[sub], key)
            continue
        if head not in _SECTIONS:
            raise ConfigError(f"override {key!r}: unknown section {head!r} (known: "
                              f"{', '.join(list(_SECTIONS) + ['stages'])})")
        hints = typing.get_type_hints(_SECTIONS[head])
        sub = parts[1]
        if sub not in hints:
            raise ConfigError(f"override {key!r}: unknown key {head}.{sub} (known in [{head}]: "
                              f"{', '.join(sorted(hints))})")
        if len(parts) == 2:
            d[head][sub] = _parse_scalar(text, hints[sub], key)
        elif hints[sub] is dict and len(parts) == 3:
            d[head][sub][parts[2]] = _parse_scalar(text, None, key)
        else:
            raise ConfigError(f"override {key!r}: {head}.{sub} has no sub-keys")
    return config_from_dict(d)
