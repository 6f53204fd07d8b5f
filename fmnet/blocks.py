"""Small building blocks shared by the networks: conv + LeakyReLU, dense conv stacks, resizing helpers."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["conv", "Conv2d", "conv2d_few_outputs", "DenseStack", "upsample_flow", "resize_to", "compute_dtype"]


def compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype the convolutions run in: the autocast dtype when autocast is on for ``x``'s device, else
    ``x.dtype``."""
    dev = x.device.type
    if torch.is_autocast_enabled(dev):
        return torch.get_autocast_dtype(dev)
    return x.dtype

#: Convolutions with at most ``FEW_OUTPUTS`` output channels, at least ``FEW_OUTPUTS_MIN_INPUTS`` input channels
#: and a kernel larger than 1x1 run as one matrix product at inference on the CPU (:func:`conv2d_few_outputs`):
#: oneDNN vectorises over the output channels, so the flow heads' 3x3 convs with 2 outputs ran at 4 GMAC/s on
#: one AVX-512 core against 25-35 for 16-64 outputs. Measured in the shipped network's predict (docs/performance.md):
#: the level-1 flow head 15.0 -> 3.9 ms; convs with few inputs (the pyramid's 8 -> 8, the depth heads' 16 -> 1)
#: and 1x1 convs were slower that way, hence the bounds.
FEW_OUTPUTS = 4
FEW_OUTPUTS_MIN_INPUTS = 64


def conv2d_few_outputs(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """A stride-1, 'same'-padded (zeros) convolution as one matrix product and shifted adds.

    All ``kh * kw`` taps' ``(O, C)`` weights are stacked into one ``(kh kw O, C)`` matrix that multiplies the
    input once; each tap's ``O`` output maps are then added into the result at their offset. For few output
    channels this is several times faster than a direct convolution on the CPU (the input is read once, the
    product has ``kh kw O`` rows). Under autocast the product runs in the autocast dtype and the taps are summed
    in float32, as a convolution accumulates.

    Args:
        x: ``(B, C, H, W)``.
        weight: ``(O, C, kh, kw)``, odd ``kh`` and ``kw``.
        bias: ``(O,)`` or None.

    Returns:
        ``(B, O, H, W)``: ``F.conv2d(x, weight, bias, padding=(kh // 2, kw // 2))`` up to rounding (the sums run
        in another order), in the dtype the convolution would return.
    """
    B, C, H, W = x.shape
    O, _, kh, kw = weight.shape
    out_dtype = compute_dtype(x)
    acc = torch.float32 if out_dtype in (torch.bfloat16, torch.float16) else out_dtype
    w = weight.permute(2, 3, 0, 1).reshape(kh * kw * O, C)
    y = torch.matmul(w, x.reshape(B, C, H * W)).to(acc).view(B, kh, kw, O, H, W)
    ry, rx = kh // 2, kw // 2
    out = y[:, ry, rx].clone()
    for i in range(kh):
        dy = i - ry
        for j in range(kw):
            dx = j - rx
            if (dy == 0 and dx == 0) or abs(dy) >= H or abs(dx) >= W:
                continue
            out[:, :, max(0, -dy):H - max(0, dy), max(0, -dx):W - max(0, dx)] += \
                y[:, i, j, :, max(0, dy):H + min(0, dy), max(0, dx):W + min(0, dx)]
    if bias is not None:
        out += bias.to(acc).view(1, O, 1, 1)
    return out.to(out_dtype)


class Conv2d(nn.Conv2d):
    """``nn.Conv2d`` (the same parameters and state-dict keys) whose inference without autograd on the CPU, for
    at most :data:`FEW_OUTPUTS` output and at least :data:`FEW_OUTPUTS_MIN_INPUTS` input channels, a kernel
    larger than 1x1, stride 1 and 'same' zero padding, runs through :func:`conv2d_few_outputs`; training,
    tracing and other devices use the convolution itself."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (self.out_channels <= FEW_OUTPUTS and self.in_channels >= FEW_OUTPUTS_MIN_INPUTS
                and self.kernel_size != (1, 1) and x.device.type == "cpu" and not torch.is_grad_enabled()
                and not torch.jit.is_tracing() and not torch.jit.is_scripting() and x.dim() == 4
                and self.groups == 1 and self.stride == (1, 1) and self.dilation == (1, 1)
                and self.padding_mode == "zeros" and self.kernel_size[0] % 2 == 1 and self.kernel_size[1] % 2 == 1
                and self.padding == (self.kernel_size[0] // 2, self.kernel_size[1] // 2)):
            return conv2d_few_outputs(x, self.weight, self.bias)
        return super().forward(x)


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
    layers: list[nn.Module] = [Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2)]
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
