"""Semi-global matching: cost aggregation along 8 scanline directions (Hirschmueller 2008), vectorised in torch.

Each path is a loop over one image axis; every step updates all pixels of the other axis and all labels at once.
Diagonal paths reuse the column loop with the previous column shifted by one row.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _path_along_columns(cost: torch.Tensor, p1: float, p2: float, row_shift: int) -> torch.Tensor:
    """Aggregate ``cost (D, H, W)`` left to right; the predecessor of (y, x) is (y - row_shift, x - 1)."""
    D, H, W = cost.shape
    out = torch.empty_like(cost)
    prev = cost[:, :, 0]
    out[:, :, 0] = prev
    inf = torch.full((1, H), float("inf"), dtype=cost.dtype)
    for x in range(1, W):
        if row_shift == 1:
            p = F.pad(prev[:, :-1], (1, 0))  # rows without a predecessor restart from zero
        elif row_shift == -1:
            p = F.pad(prev[:, 1:], (0, 1))
        else:
            p = prev
        m = p.min(dim=0, keepdim=True).values
        up = torch.cat([p[1:], inf], dim=0) + p1
        down = torch.cat([inf, p[:-1]], dim=0) + p1
        best = torch.minimum(torch.minimum(p, m + p2), torch.minimum(up, down))
        prev = cost[:, :, x] + best - m
        out[:, :, x] = prev
    return out


def sgm_aggregate(cost: torch.Tensor, p1: float, p2: float) -> torch.Tensor:
    """Sum of the 8 SGM path costs of a cost volume.

    ``L_r(p, d) = C(p, d) + min(L_r(p - r, d), L_r(p - r, d +- 1) + P1, min_k L_r(p - r, k) + P2)
    - min_k L_r(p - r, k)`` for the 8 horizontal, vertical and diagonal directions ``r``.

    Args:
        cost: ``(D, H, W)`` matching cost (labels first), finite.
        p1: penalty of a one-label change between neighbours.
        p2: penalty of a larger change (``p2 >= p1``).

    Returns:
        ``(D, H, W)`` aggregated cost.

    Raises:
        ValueError: wrong shape, non-finite cost, or penalties out of order.
    """
    if cost.ndim != 3 or cost.shape[0] < 2:
        raise ValueError(f"cost: expected shape (D, H, W) with D >= 2, got {tuple(cost.shape)}")
    if not torch.isfinite(cost).all():
        raise ValueError("cost: contains non-finite values")
    if not (0 <= p1 <= p2):
        raise ValueError(f"p1/p2: need 0 <= p1 <= p2, got p1={p1}, p2={p2}")
    total = torch.zeros_like(cost)
    for flip in (False, True):
        c = cost.flip(2) if flip else cost
        for shift in (0, 1, -1):
            a = _path_along_columns(c, p1, p2, shift)
            total += a.flip(2) if flip else a
        ct = cost.transpose(1, 2)
        ct = ct.flip(2) if flip else ct
        a = _path_along_columns(ct.contiguous(), p1, p2, 0)
        a = a.flip(2) if flip else a
        total += a.transpose(1, 2)
    return total
