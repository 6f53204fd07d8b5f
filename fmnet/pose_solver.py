"""The geometric pose head: learned per-pixel confidences and a differentiable weighted essential-matrix solve.

The alternative to the paper's regression head (:class:`fmnet.pose_head.PoseHead`), selected by
``FlowMotionConfig.pose_solver = "essential"``. At a pose level it turns the level's flow into correspondences
``[x, x + w]``, predicts a confidence for each from the flow-estimator features (a 3x3 and a 1x1 conv, sigmoid),
and solves the relative pose with ``fmgeo.pose_from_flow`` (weighted normalised 8-point, IRLS with Cauchy weights
on the Sampson distance, cheirality). Nothing about the scene, the camera or the baseline is regressed, so the
pose follows the correspondences on any data; the gradient of the motion loss reaches the confidences and the
flow through the solve.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as nnf
from torch import nn

import fmgeo
from fmnet.blocks import Conv2d, conv

__all__ = ["EssentialPoseHead"]

_PRIOR_STEPS = 8  # the fewest Sampson steps from a motion prior (the shipped network's refine_steps)


class EssentialPoseHead(nn.Module):
    """Per-pixel confidences + ``fmgeo.pose_from_flow``.

    Args:
        feature_channels: channels of the flow-estimator features.
        hidden_channels: channels of the 3x3 conv of the confidence branch.
        iterations: IRLS solves of the weighted 8-point.
        sigma_px: robust scale of the IRLS weights in pixels of the level.
        slope: LeakyReLU negative slope.
        refine_steps: Gauss-Newton steps on the Sampson error after the 8-point (``fmgeo.refine_pose_sampson``).
        max_points: solve on at most about this many pixels (a regular stride over the level); 0 = every pixel.
            The confidences are computed at the solved pixels only (the 3x3 conv at the solve's stride gives the
            same values there as the dense conv subsampled, at ``1 / stride**2`` of the cost).
        eval_refine_steps: the Gauss-Newton steps in eval mode (None = ``refine_steps``, as in training): a
            cheaper inference setting without parameters (``FlowMotionConfig.pose_eval_refine``).

    Shape:
        ``features (M, C, h, w)``, ``flow (M, 2, h, w)``, ``K (M, 3, 3)`` -> ``r (M, 3)`` axis-angle,
        ``t (M, 3)`` unit, ``R (M, 3, 3)``, ``weights (M, 1, h, w)`` (0 at the pixels the solve does not use).
    """

    def __init__(self, feature_channels: int, hidden_channels: int = 16, iterations: int = 5,
                 sigma_px: float = 0.5, slope: float = 0.1, refine_steps: int = 0, max_points: int = 0,
                 eval_refine_steps: int | None = None) -> None:
        super().__init__()
        self.hidden = conv(feature_channels + 2, hidden_channels, 3, 1, slope)
        self.logit = Conv2d(hidden_channels, 1, 1)
        nn.init.normal_(self.logit.weight, std=1e-3)
        nn.init.constant_(self.logit.bias, 2.0)  # start with every confidence about 0.88 (plain 8-point + IRLS)
        self.iterations = int(iterations)
        self.sigma_px = float(sigma_px)
        self.refine_steps = int(refine_steps)
        self.max_points = int(max_points)
        self.eval_refine_steps = None if eval_refine_steps is None else int(eval_refine_steps)

    def forward(self, features: torch.Tensor, flow: torch.Tensor, K: torch.Tensor,
                init: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The pose of each pair; ``init`` ``(R (M, 3, 3), t (M, 3))``: start the Sampson steps from this pose
        instead of the weighted 8-point + IRLS (``fmgeo.pose_from_flow``'s ``init``; a motion prior, at least 8
        steps even where the eval setting has fewer)."""
        h, w = flow.shape[-2:]
        scale = flow.new_tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)]).reshape(1, 2, 1, 1)
        x = torch.cat([features, (flow * scale).to(features.dtype)], dim=1)
        geo = torch.float64 if flow.dtype == torch.float64 else torch.float32  # geometry never in half precision
        stride = max(1, math.ceil(math.sqrt(h * w / self.max_points))) if self.max_points > 0 else 1
        if stride > 1:  # the confidences of the solved pixels only: the 3x3 conv evaluated at the solve's stride
            c = self.hidden[0]
            hidden = self.hidden[1:](nnf.conv2d(x, c.weight, c.bias, stride=stride, padding=c.padding))
            sparse = torch.sigmoid(self.logit(hidden).to(geo))
            weights = sparse.new_zeros(flow.shape[0], 1, h, w)
            weights[..., ::stride, ::stride] = sparse
        else:
            weights = torch.sigmoid(self.logit(self.hidden(x)).to(geo))
        steps = self.refine_steps if self.training or self.eval_refine_steps is None else self.eval_refine_steps
        if init is not None:
            steps = max(steps, self.refine_steps, _PRIOR_STEPS)
            init = (init[0].to(geo), init[1].to(geo))
        R, t = fmgeo.pose_from_flow(flow.to(geo), K.to(geo), weights, self.iterations, self.sigma_px, steps,
                                    stride=stride, init=init)
        r = fmgeo.matrix_to_axis_angle(R)
        return r, t, R, weights
