"""Small tensor operations that torch computes slowly on images.

``torch.linalg.vector_norm`` over the channel dimension of an NCHW tensor is a strided reduction that runs 30-60x
slower on the CPU than a sum of squares (measured: 7.8 ms vs 0.13 ms for ``(1, 3, 256, 320)`` float32, one
thread). :func:`vector_norm` gives the same values, and a zero gradient at the zero vector (as torch's norm does),
so degenerate inputs stay finite. ``torch.linalg.cross`` over the channels of an NCHW tensor is slow the same way
(3.4 ms vs 0.43 ms for two ``(1, 3, 256, 320)`` float32 tensors): :func:`cross` spells it out.
"""

from __future__ import annotations

import torch

__all__ = ["cross", "vector_norm"]


def vector_norm(x: torch.Tensor, dim: int, keepdim: bool = False) -> torch.Tensor:
    """Euclidean norm of ``x`` along ``dim`` (``x.norm(dim=dim, keepdim=keepdim)``), fast on image tensors."""
    sq = (x * x).sum(dim=dim, keepdim=keepdim)
    positive = sq > 0
    return torch.where(positive, torch.where(positive, sq, torch.ones_like(sq)).sqrt(), torch.zeros_like(sq))


def cross(a: torch.Tensor, b: torch.Tensor, dim: int) -> torch.Tensor:
    """Cross product of 3-vectors along ``dim`` (``torch.linalg.cross(a, b, dim=dim)``), fast on image tensors."""
    a1, a2, a3 = a.unbind(dim)
    b1, b2, b3 = b.unbind(dim)
    return torch.stack([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1], dim=dim)
