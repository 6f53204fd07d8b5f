"""The per-level flow estimator of the flow-motion network."""

from __future__ import annotations

import torch
from torch import nn

from fmnet.blocks import DenseStack, compute_dtype, conv

__all__ = ["FlowEstimator"]


class FlowEstimator(nn.Module):
    """Dense conv stack on [cost volume, source features, initial flow, up-features] -> flow residual.

    The flow of the level is ``flow_init + residual``, ``flow_init`` being the upsampled (and, at epipolar levels,
    regularised) flow of the coarser level (zeros at level 5).

    Args:
        cost_channels: samples per pixel of the cost volume.
        feature_channels: channels of the source pyramid features of the level.
        widths: five dense conv widths.
        upfeat_in: channels of the up-features from the coarser level (0 at level 5).
        upfeat_out: channels of the up-features this level passes on (0 at level 1).
        slope: LeakyReLU negative slope.

    Shape:
        inputs ``(M, cost_channels, h, w)``, ``(M, feature_channels, h, w)``, ``(M, 2, h, w)``,
        ``(M, upfeat_in, h, w)`` or None; outputs flow ``(M, 2, h, w)``, features ``(M, out_channels, h, w)``,
        up-features ``(M, upfeat_out, 2h, 2w)`` or None.
    """

    def __init__(self, cost_channels: int, feature_channels: int, widths: tuple[int, ...], upfeat_in: int,
                 upfeat_out: int, slope: float = 0.1) -> None:
        super().__init__()
        self.cost_channels = cost_channels
        self.in_channels = cost_channels + feature_channels + 2 + upfeat_in
        self.dense = DenseStack(self.in_channels, tuple(widths), slope)
        self.out_channels = self.dense.out_channels
        self.cost_act = nn.LeakyReLU(slope)
        self.predict = conv(self.out_channels, 2, 3, 1, slope=None)
        self.upfeat = (nn.ConvTranspose2d(self.out_channels, upfeat_out, 4, stride=2, padding=1)
                       if upfeat_out > 0 else None)

    def forward(self, cost: torch.Tensor, feat: torch.Tensor, flow_init: torch.Tensor,
                upfeat: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        parts = [self.cost_act(cost), feat, flow_init]
        if upfeat is not None:
            parts.append(upfeat)
        # Under autocast the float32 flow (from fmgeo's geometry) would promote the whole dense stack's
        # concatenations to float32 and every conv would cast them back: concatenate in the compute dtype.
        dt = compute_dtype(cost)
        x = self.dense(torch.cat([p.to(dt) for p in parts], dim=1))
        flow = flow_init + self.predict(x)
        up = self.upfeat(x) if self.upfeat is not None else None
        return flow, x, up
