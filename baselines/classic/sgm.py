"""Semi-global matching: cost aggregation along 8 scanline directions (Hirschmueller 2008), vectorised in torch.

Each path is a loop over one image axis; every step updates all pixels of the other axis and all labels at once.
Diagonal paths reuse the column loop with the previous column shifted by one row. The volume is laid out with the
loop axis first so every step reads and writes contiguous memory.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _accumulate_paths(cost: torch.Tensor, total: torch.Tensor, p1: float, p2: float, reverse: bool,
                      shift: int) -> None:
    """Add one path's aggregated cost to ``total``; both ``(L, D, M)`` with the loop axis ``L`` first.

    The predecessor of (l, m) is (l - 1, m - shift) (``l + 1`` when ``reverse``); rows without one restart.
    """
    L, D, M = cost.shape
    order = range(L - 1, -1, -1) if reverse else range(L)
    inf = torch.full((1, M), float("inf"), dtype=cost.dtype)
    prev = None
    for l in order:
        if prev is None:
            cur = cost[l].clone()
        else:
            if shift == 1:
                p = F.pad(prev[:, :-1], (1, 0))
            elif shift == -1:
                p = F.pad(prev[:, 1:], (0, 1))
            else:
                p = prev
            m = p.min(dim=0, keepdim=True).values
            best = torch.minimum(torch.minimum(p, m + p2),
                                 torch.minimum(torch.cat([p[1:], inf], dim=0), torch.cat([inf, p[:-1]], dim=0)) + p1)
            cur = cost[l] + best - m
        total[l] += cur
        prev = cur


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
    by_col = cost.permute(2, 0, 1).contiguous()  # (W, D, H): loop over columns
    total_col = torch.zeros_like(by_col)
    for reverse in (False, True):
        for shift in (0, 1, -1):
            _accumulate_paths(by_col, total_col, p1, p2, reverse, shift)
    by_row = cost.permute(1, 0, 2).contiguous()  # (H, D, W): loop over rows
    total_row = torch.zeros_like(by_row)
    for reverse in (False, True):
        _accumulate_paths(by_row, total_row, p1, p2, reverse, 0)
    return total_col.permute(1, 2, 0) + total_row.permute(1, 0, 2)
