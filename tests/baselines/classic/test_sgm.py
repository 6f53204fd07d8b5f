import itertools

import pytest
import torch

from baselines.classic import sgm_aggregate


def _reference(cost, p1, p2):
    """Loop-by-loop SGM over the 8 directions."""
    D, H, W = cost.shape
    total = torch.zeros_like(cost)
    for dy, dx in [(0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)]:
        L = torch.zeros_like(cost)
        ys = range(H) if dy >= 0 else range(H - 1, -1, -1)
        xs = range(W) if dx >= 0 else range(W - 1, -1, -1)
        order = sorted(itertools.product(ys, xs), key=lambda p: (p[0] * dy if dy else 0) + (p[1] * dx if dx else 0))
        for y, x in order:
            py, px = y - dy, x - dx
            if not (0 <= py < H and 0 <= px < W):
                L[:, y, x] = cost[:, y, x]
                continue
            prev = L[:, py, px]
            m = prev.min()
            for d in range(D):
                cands = [prev[d], m + p2]
                if d > 0:
                    cands.append(prev[d - 1] + p1)
                if d < D - 1:
                    cands.append(prev[d + 1] + p1)
                L[d, y, x] = cost[d, y, x] + min(cands) - m
        total += L
    return total


class TestSgmAggregate:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_matches_reference(self, dtype):
        g = torch.Generator().manual_seed(0)
        cost = torch.rand(4, 5, 6, generator=g, dtype=dtype)
        out = sgm_aggregate(cost, 0.1, 0.4)
        ref = _reference(cost, 0.1, 0.4)
        assert out.dtype == dtype and out.shape == cost.shape
        err = (out - ref).abs().max()
        assert err < 1e-5, f"differs from the loop reference by {err:.2e}"

    def test_zero_penalties_give_eight_times_cost(self):
        cost = torch.rand(3, 7, 9, generator=torch.Generator().manual_seed(1))
        assert torch.allclose(sgm_aggregate(cost, 0.0, 0.0), 8 * cost, atol=1e-6)

    def test_smooths_noisy_labels(self):
        g = torch.Generator().manual_seed(2)
        D, H, W = 16, 30, 40
        truth = 5
        cost = torch.rand(D, H, W, generator=g)
        cost[truth] -= 0.45  # weak, noisy evidence for one label everywhere
        raw = ((cost.argmin(0) - truth).abs() <= 1).float().mean()
        agg = ((sgm_aggregate(cost, 0.05, 0.5).argmin(0) - truth).abs() <= 1).float().mean()
        assert agg > 0.9 and agg > raw + 0.25, f"labels within 1 of the truth: {raw:.2f} raw, {agg:.2f} after SGM"

    @pytest.mark.parametrize("shape", [(5, 5), (1, 4, 4), (2, 3, 4, 5)])
    def test_bad_shape(self, shape):
        with pytest.raises(ValueError, match="cost"):
            sgm_aggregate(torch.rand(shape), 0.1, 0.2)

    def test_bad_penalties_and_values(self):
        with pytest.raises(ValueError, match="p1/p2"):
            sgm_aggregate(torch.rand(3, 4, 4), 0.5, 0.1)
        c = torch.rand(3, 4, 4)
        c[0, 0, 0] = float("inf")
        with pytest.raises(ValueError, match="non-finite"):
            sgm_aggregate(c, 0.1, 0.2)
