"""Small building blocks shared by the networks: conv + LeakyReLU, dense conv stacks, resizing helpers."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["conv", "DenseStack", "upsample_flow", "resize_to", "compute_dtype"]


def compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype the convolutions run in: the autocast dtype when autocast is on for ``x``'s device, else
    ``x.dtype``."""
    dev = x.device.type
    if torch.is_autocast_enabled(dev):
        return torch.get_autocast_dtype(dev)
    return x.dtype


def conv(in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, slope: float | None = 0.1) -> nn.Sequential:
    """A 'same'-padded conv followed by LeakyReLU(slope) (no activation when ``slope`` is None).

    Args:
        in_ch: input channels.
        out_ch: output channels.
        kernel: odd kernel size.
        stride: 1 or 2.
        slope: LeakyReLU negative slope, or None for a linear conv.

    Returns:
        ``nn.Sequential`` mapping ``(B, in_ch, H, W)`` to ``(B, out_ch, H / stride, W / stride)``.
    """
    layers: list[nn.Module] = [nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2)]
    if slope is not None:
        layers.append(nn.LeakyReLU(slope, inplace=True))
    return nn.Sequential(*layers)


class DenseStack(nn.Module):
    """DenseNet-style stack: each 3x3 conv's output is concatenated to its input.

    Args:
        in_ch: input channels.
        widths: output channels of the successive convs.
        slope: LeakyReLU negative slope.

    Shape:
        ``(B, in_ch, H, W) -> (B, in_ch + sum(widths), H, W)``; ``out_channels`` holds the latter.
    """

    def __init__(self, in_ch: int, widths: tuple[int, ...], slope: float = 0.1) -> None:
        super().__init__()
        self.layers = nn.ModuleList()
        ch = in_ch
        for w in widths:
            self.layers.append(conv(ch, w, 3, 1, slope))
            ch += w
        self.out_channels = ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() or torch.jit.is_tracing() or torch.jit.is_scripting():
            for layer in self.layers:
                x = torch.cat([layer(x), x], dim=1)
            return x
        return self._forward_into_buffer(x)

    def _forward_into_buffer(self, x: torch.Tensor) -> torch.Tensor:
        """Inference without autograd: the stack's output is one buffer, filled from its end (the input) towards
        its start, so each conv reads the channel suffix written so far and only its own output is copied, instead
        of every concatenation copying all the channels before it (the same values as the ``torch.cat`` form; the
        suffix of a batch of one is contiguous, so the convs read it in place)."""
        B, C, H, W = x.shape
        out = x.new_empty(B, self.out_channels, H, W)
        off = self.out_channels - C
        out[:, off:] = x
        for layer in self.layers:
            y = layer(out[:, off:])
            off -= y.shape[1]
            out[:, off:off + y.shape[1]] = y
        return out


def upsample_flow(flow: torch.Tensor, factor: int = 2) -> torch.Tensor:
    """Bilinear upsampling of a flow field, its vectors multiplied by ``factor``.

    Args:
        flow: ``(B, 2, H, W)`` in pixels of its resolution.
        factor: integer scale.

    Returns:
        ``(B, 2, factor H, factor W)`` in pixels of the new resolution.
    """
    return factor * F.interpolate(flow, scale_factor=factor, mode="bilinear", align_corners=False)


def resize_to(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of ``(B, C, H, W)`` to ``size = (H', W')`` (no-op when already that size)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)
