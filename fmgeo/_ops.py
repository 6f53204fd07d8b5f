"""Small tensor operations that torch computes slowly on images.

``torch.linalg.vector_norm`` over the channel dimension of an NCHW tensor is a strided reduction that runs 30-60x
slower on the CPU than a sum of squares (measured: 7.8 ms vs 0.13 ms for ``(1, 3, 256, 320)`` float32, one
thread). :func:`vector_norm` gives the same values, and a zero gradient at the zero vector (as torch's norm does),
so degenerate inputs stay finite.
"""

from __future__ import annotations

import torch

__all__ = ["vector_norm"]


def vector_norm(x: torch.Tensor, dim: int, keepdim: bool = False) -> torch.Tensor:
    """Euclidean norm of ``x`` along ``dim`` (``x.norm(dim=dim, keepdim=keepdim)``), fast on image tensors."""
    sq = (x * x).sum(dim=dim, keepdim=keepdim)
    positive = sq > 0
    return torch.where(positive, torch.where(positive, sq, torch.ones_like(sq)).sqrt(), torch.zeros_like(sq))
