"""Padding of images to a multiple of the network's stride, cropping of its outputs back, and the network size for an
image of a given pixel budget (:func:`default_size`)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["InputPadder", "default_size"]


class InputPadder:
    """Replicate-pads the right and bottom of ``(..., H, W)`` tensors up to a multiple of ``multiple``.

    Padding only at the right/bottom keeps pixel ``(u, v)`` where it was, so the intrinsics need no change.

    Args:
        height: input height ``H``.
        width: input width ``W``.
        multiple: the padded size is the next multiple of this (32 for the 5-level pyramid).

    Example:
        >>> p = InputPadder(190, 250)
        >>> p.padded_size
        (192, 256)
        >>> p.unpad(p.pad(torch.zeros(1, 3, 190, 250))).shape
        torch.Size([1, 3, 190, 250])
    """

    def __init__(self, height: int, width: int, multiple: int = 32) -> None:
        if height <= 0 or width <= 0 or multiple <= 0:
            raise ValueError(f"InputPadder: height, width and multiple must be > 0, got {height}, {width}, "
                             f"{multiple}")
        self.height, self.width = int(height), int(width)
        self.pad_bottom = (-self.height) % multiple
        self.pad_right = (-self.width) % multiple
        self.padded_size = (self.height + self.pad_bottom, self.width + self.pad_right)

    def pad(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., H, W)`` -> ``(..., H', W')`` by replicating the last row/column."""
        if tuple(x.shape[-2:]) != (self.height, self.width):
            raise ValueError(f"InputPadder.pad: expected size {self.height}x{self.width} (HxW), got "
                             f"{tuple(x.shape[-2:])}")
        if self.pad_bottom == 0 and self.pad_right == 0:
            return x
        lead = x.shape[:-2]
        flat = x.reshape(-1, 1, self.height, self.width) if x.dim() != 4 else x
        out = F.pad(flat, (0, self.pad_right, 0, self.pad_bottom), mode="replicate")
        return out.reshape(*lead, *self.padded_size)

    def unpad(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., H', W')`` -> ``(..., H, W)`` (crops the padding)."""
        return x[..., : self.height, : self.width]


def default_size(width: int, height: int, pixels: int = 320 * 256, multiple: int = 32) -> tuple[int, int]:
    """The network input size for an image: about ``pixels`` pixels, sides multiples of ``multiple``, same aspect.

    A 640x480 image gives 320x256, a 1920x1080 one 384x224, a 320x256 one stays 320x256.

    Args:
        width: image width in pixels.
        height: image height in pixels.
        pixels: the pixel count to aim for (the model's training resolution).
        multiple: both sides are rounded to a multiple of this (at least ``multiple``).

    Returns:
        ``(W, H)``.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    aspect = width / height
    w_exact = (pixels * aspect) ** 0.5
    h_exact = w_exact / aspect
    w = max(multiple, int(round(w_exact / multiple)) * multiple)
    h = max(multiple, int(round(h_exact / multiple)) * multiple)
    return w, h
