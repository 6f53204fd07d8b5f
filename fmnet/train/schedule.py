"""Learning-rate schedules of a stage: linear warm-up, then constant, cosine or step decay."""

from __future__ import annotations

import math

import torch

from fmnet.train.config import StageConfig

__all__ = ["lr_factor", "scheduler_from_stage"]


def lr_factor(step: int, stage: StageConfig) -> float:
    """Multiplier of the stage's base LR before optimiser step ``step`` (0-based, within the stage).

    Args:
        step: step index within the stage, ``0 <= step < stage.steps``.
        stage: the stage (``schedule``, ``warmup``, ``min_lr_ratio``, ``step_every``, ``gamma``, ``steps``).

    Returns:
        The factor in ``(0, 1]``.
    """
    if stage.warmup > 0 and step < stage.warmup:
        return (step + 1) / stage.warmup
    if stage.schedule == "constant":
        return 1.0
    if stage.schedule == "step":
        return stage.gamma ** ((step - stage.warmup) // stage.step_every)
    span = max(stage.steps - stage.warmup - 1, 1)
    progress = min(max((step - stage.warmup) / span, 0.0), 1.0)
    return stage.min_lr_ratio + (1.0 - stage.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def scheduler_from_stage(optimizer: torch.optim.Optimizer, stage: StageConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """A ``LambdaLR`` applying :func:`lr_factor`; its ``state_dict`` goes into the checkpoints."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, stage))
