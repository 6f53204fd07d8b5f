"""Tests of fmnet.fusion: masked mean pooling over views and the fusion decoder."""

from __future__ import annotations

import pytest
import torch

from fmnet.fusion import FusionDecoder, mean_pool_views


class TestMeanPoolViews:
    @pytest.mark.parametrize("B,N", [(1, 1), (2, 4)])
    def test_unmasked_is_mean(self, B, N):
        c = torch.randn(B, N, 3, 4, 5)
        assert torch.allclose(mean_pool_views(c), c.mean(1))

    def test_mask_ignores_invalid_views(self):
        c = torch.randn(2, 3, 2, 4, 4, dtype=torch.float64)
        mask = torch.tensor([[True, False, True], [False, True, False]])
        c_junk = c.clone()
        c_junk[~mask] = 1e6
        out = mean_pool_views(c_junk, mask)
        assert torch.allclose(out[0], (c[0, 0] + c[0, 2]) / 2) and torch.allclose(out[1], c[1, 1])

    def test_gradcheck(self):
        c = torch.randn(1, 3, 2, 2, 2, dtype=torch.float64, requires_grad=True)
        mask = torch.tensor([[True, False, True]])
        assert torch.autograd.gradcheck(lambda x: mean_pool_views(x, mask), (c,))


class TestFusionDecoder:
    @pytest.mark.parametrize("B", [1, 2])
    def test_shapes(self, B):
        chans = (4, 5, 6, 7, 8)
        dec = FusionDecoder(chans, (8, 8, 8, 8), (3, 3, 3, 3))
        codes = [torch.rand(B, c, 64 >> lv, 96 >> lv) for lv, c in zip(range(1, 6), chans)]
        out = dec(codes, torch.rand(B, 3, 64, 96))
        assert [tuple(o.shape) for o in out] == [(B, 1, 64 >> lv, 96 >> lv) for lv in (3, 2, 1)]
