"""Multi-view fusion: mean-pooling of per-pair depth codes and the fusion decoder."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fmnet.blocks import conv, resize_to

__all__ = ["mean_pool_views", "FusionDecoder"]


def mean_pool_views(codes: torch.Tensor, view_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of per-view codes over the valid views, ``dc'(x) = 1/N_valid sum_i dc_i(x)``.

    Args:
        codes: ``(B, N, C, h, w)`` depth codes of the N source-target pairs.
        view_mask: ``(B, N)`` bool, True for views that exist (None = all). A batch element without any valid
            view gets zeros (the caller rejects that case at the public boundary).

    Returns:
        ``(B, C, h, w)``.
    """
    if view_mask is None:
        return codes.mean(dim=1)
    m = view_mask.to(codes.dtype).reshape(*view_mask.shape, 1, 1, 1)
    return (codes * m).sum(dim=1) / m.sum(dim=1).clamp(min=1.0)


class FusionDecoder(nn.Module):
    """Decoder of the pooled depth codes together with the source image; log-depth at levels 3, 2, 1.

    From the level-5 code, each step upsamples x2 (bilinear + 3x3 conv), concatenates the pooled code of the level,
    features of the source image (a small stride-2 encoder) and, at levels 2 and 1, the upsampled log-depth of the
    coarser level, then applies two 3x3 convs. Log-depth predictions are soft-clamped to ``[-m, m]`` with
    ``m * tanh(x / m)``.

    Args:
        code_channels: channels of the depth codes at levels 1..5.
        decoder_channels: channels at levels 4..1.
        image_channels: channels of the source-image encoder at levels 1..4.
        max_log_depth: the clamp ``m``.
        slope: LeakyReLU negative slope.

    Shape:
        ``codes`` list of 5 ``(B, code_channels[l-1], H / 2**l, W / 2**l)`` (level 1 first), ``source``
        ``(B, 3, H, W)`` -> list of 3 log-depths ``(B, 1, H / 2**l, W / 2**l)`` for levels 3, 2, 1.
    """

    def __init__(self, code_channels: tuple[int, ...], decoder_channels: tuple[int, ...],
                 image_channels: tuple[int, ...], max_log_depth: float = 10.0, slope: float = 0.1) -> None:
        super().__init__()
        self.max_log_depth = float(max_log_depth)
        img = []
        ch = 3
        for c in image_channels:
            img.append(nn.Sequential(conv(ch, c, 3, 2, slope), conv(c, c, 3, 1, slope)))
            ch = c
        self.image_encoder = nn.ModuleList(img)
        self.up = nn.ModuleList()
        self.fuse = nn.ModuleList()
        self.predict = nn.ModuleDict()
        ch = code_channels[4]
        for i, level in enumerate((4, 3, 2, 1)):
            dc = decoder_channels[i]
            self.up.append(conv(ch, dc, 3, 1, slope))
            in_ch = dc + code_channels[level - 1] + image_channels[level - 1] + (1 if level <= 2 else 0)
            self.fuse.append(nn.Sequential(conv(in_ch, dc, 3, 1, slope), conv(dc, dc, 3, 1, slope)))
            if level <= 3:
                self.predict[str(level)] = conv(dc, 1, 3, 1, slope=None)
            ch = dc

    def forward(self, codes: list[torch.Tensor], source: torch.Tensor,
                anchors: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
        """Log-depths at levels 3, 2, 1; with ``anchors`` (log-depths at levels 3, 2, 1) the predictions are
        residuals over them (and the residual, not the absolute log-depth, feeds the next finer level)."""
        img_feats = []
        x = source - 0.5
        for stage in self.image_encoder:
            x = stage(x)
            img_feats.append(x)
        x = codes[4]
        log_depths: list[torch.Tensor] = []
        residuals: list[torch.Tensor] = []
        for i, level in enumerate((4, 3, 2, 1)):
            skip = codes[level - 1]
            x = self.up[i](F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False))
            parts = [x, skip, img_feats[level - 1]]
            if level <= 2:
                parts.append(resize_to((residuals if anchors is not None else log_depths)[-1], skip.shape[-2:]))
            x = self.fuse[i](torch.cat(parts, dim=1))
            if level <= 3:
                raw = self.predict[str(level)](x)
                m = self.max_log_depth
                if anchors is not None:
                    residuals.append(raw)
                    raw = raw + anchors[3 - level].to(raw.dtype)
                log_depths.append(m * torch.tanh(raw / m))
        return log_depths

    def reset_outputs(self) -> None:
        """Zero the log-depth output convs (a residual decoder warm-started from an absolute one starts at 0)."""
        for head in self.predict.values():
            for mod in head.modules():
                if isinstance(mod, nn.Conv2d):
                    nn.init.zeros_(mod.weight)
                    nn.init.zeros_(mod.bias)
