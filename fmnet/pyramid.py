"""The shared feature pyramid of the flow-motion network."""

from __future__ import annotations

import torch
from torch import nn

from fmnet.blocks import conv

__all__ = ["FeaturePyramid"]


class FeaturePyramid(nn.Module):
    """Five conv levels, each one 3x3 stride-2 conv and two 3x3 stride-1 convs with LeakyReLU.

    The same weights process the source and the targets.

    Args:
        channels: output channels of levels 1..5 (finest first).
        slope: LeakyReLU negative slope.

    Shape:
        ``(B, 3, H, W)`` -> list of 5 tensors, level 1 first: ``(B, channels[l-1], H / 2**l, W / 2**l)``.
    """

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 96, 128), slope: float = 0.1) -> None:
        super().__init__()
        self.channels = tuple(channels)
        self.levels = nn.ModuleList()
        in_ch = 3
        for ch in self.channels:
            self.levels.append(nn.Sequential(conv(in_ch, ch, 3, 2, slope), conv(ch, ch, 3, 1, slope),
                                             conv(ch, ch, 3, 1, slope)))
            in_ch = ch

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        x = image
        for level in self.levels:
            x = level(x)
            feats.append(x)
        return feats
