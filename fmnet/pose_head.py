"""The pose head of the flow-motion network: estimator features + correspondences -> axis-angle, unit translation."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fmnet.blocks import conv

__all__ = ["PoseHead", "TRANSLATION_EPS"]

TRANSLATION_EPS = 1e-6


class PoseHead(nn.Module):
    """1x1 projection of the flow-estimator features, concatenated with the correspondences
    ``[x_n, x_n + w_n]`` (4 ch, calibrated coordinates), stride-2 convs, global mean pool, FC layers,
    ``Linear(., 6)`` = [axis-angle (3), translation (3)]; the translation is normalised to unit length with an
    eps-safe norm (a zero vector stays finite, with finite gradients).

    Args:
        feature_channels: channels of the flow-estimator features.
        proj_channels: output of the 1x1 projection (authors: 32).
        conv_channels: channels of the stride-2 3x3 convs.
        fc_channels: widths of the hidden fully connected layers.
        slope: LeakyReLU negative slope.

    Shape:
        ``features (M, feature_channels, h, w)``, ``coords (M, 4, h, w)`` -> ``r (M, 3)``, ``t (M, 3)``.
    """

    def __init__(self, feature_channels: int, proj_channels: int, conv_channels: tuple[int, ...],
                 fc_channels: tuple[int, ...], slope: float = 0.1) -> None:
        super().__init__()
        self.proj = conv(feature_channels, proj_channels, 1, 1, slope)
        convs = []
        ch = proj_channels + 4
        for c in conv_channels:
            convs.append(conv(ch, c, 3, 2, slope))
            ch = c
        self.convs = nn.Sequential(*convs)
        fcs: list[nn.Module] = []
        for c in fc_channels:
            fcs += [nn.Linear(ch, c), nn.LeakyReLU(slope, inplace=True)]
            ch = c
        self.fc = nn.Sequential(*fcs)
        self.out = nn.Linear(ch, 6)
        # Start near the identity rotation; the translation direction starts random but finite.
        nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)

    def forward(self, features: torch.Tensor, coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.proj(features), coords], dim=1)
        x = self.convs(x).mean(dim=(2, 3))
        x = self.out(self.fc(x))
        r = x[:, :3]
        t = F.normalize(x[:, 3:], dim=1, eps=TRANSLATION_EPS)
        return r, t
