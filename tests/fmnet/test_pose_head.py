"""Tests of fmnet.pose_head.PoseHead."""

from __future__ import annotations

import pytest
import torch

from fmnet.pose_head import PoseHead


class TestPoseHead:
    @pytest.mark.parametrize("M", [1, 4])
    def test_shapes_unit_translation(self, M):
        head = PoseHead(10, 4, (8, 8), (16,))
        r, t = head(torch.rand(M, 10, 16, 20), torch.rand(M, 4, 16, 20))
        assert r.shape == t.shape == (M, 3)
        err = (t.norm(dim=1) - 1).abs().max().item()
        assert err < 1e-5, f"translation norm off by {err}"

    def test_zero_output_is_finite(self):
        head = PoseHead(10, 4, (8,), (16,))
        with torch.no_grad():
            head.out.weight.zero_()
        feats = torch.rand(2, 10, 8, 8, requires_grad=True)
        r, t = head(feats, torch.rand(2, 4, 8, 8))
        (r.sum() + t.sum()).backward()
        assert bool(torch.isfinite(t).all()) and bool(torch.isfinite(head.out.weight.grad).all())

    def test_float64_gradcheck(self):
        torch.manual_seed(0)
        head = PoseHead(3, 2, (4,), (4,)).double()
        coords = torch.rand(1, 4, 4, 4, dtype=torch.float64)
        feats = torch.rand(1, 3, 4, 4, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda f: torch.cat(head(f, coords), 1), (feats,))
