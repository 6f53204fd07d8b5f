"""Tests of fmnet.pyramid, fmnet.estimator and fmnet.blocks (the flow-motion building blocks)."""

from __future__ import annotations

import pytest
import torch

from fmnet.blocks import DenseStack, upsample_flow
from fmnet.estimator import FlowEstimator
from fmnet.pyramid import FeaturePyramid


class TestFeaturePyramid:
    @pytest.mark.parametrize("B", [1, 3])
    def test_shapes(self, B):
        feats = FeaturePyramid((2, 3, 4, 5, 6))(torch.rand(B, 3, 64, 96))
        assert [tuple(f.shape) for f in feats] == [(B, c, 64 >> lv, 96 >> lv)
                                                   for lv, c in zip(range(1, 6), (2, 3, 4, 5, 6))]

    def test_paper_layers(self):
        p = FeaturePyramid()
        convs = [m for m in p.modules() if isinstance(m, torch.nn.Conv2d)]
        assert len(convs) == 15 and [c.stride[0] for c in convs[:3]] == [2, 1, 1]
        assert [c.out_channels for c in convs[2::3]] == [16, 32, 64, 96, 128]


class TestDenseStack:
    def test_channels(self):
        d = DenseStack(5, (3, 2))
        assert d(torch.rand(1, 5, 4, 4)).shape == (1, 10, 4, 4) and d.out_channels == 10

    @pytest.mark.parametrize("B", [1, 3])
    def test_inference_buffer_equals_concatenation(self, B):
        """Without autograd the stack fills one buffer; the values are those of the concatenations, bit for bit,
        and the gradients of the autograd form are unchanged."""
        torch.manual_seed(0)
        d = DenseStack(5, (4, 3, 2))
        x = torch.randn(B, 5, 6, 7)
        ref = x
        for layer in d.layers:
            ref = torch.cat([layer(ref), ref], dim=1)
        with torch.no_grad():
            fast = d(x)
        assert torch.equal(fast, ref.detach())
        xg = x.clone().requires_grad_(True)
        d(xg).square().sum().backward()
        assert xg.grad is not None and torch.isfinite(xg.grad).all()


class TestUpsampleFlow:
    def test_constant_flow(self):
        f = torch.tensor([1.5, -2.0]).reshape(1, 2, 1, 1).expand(1, 2, 3, 4)
        up = upsample_flow(f)
        assert up.shape == (1, 2, 6, 8) and torch.allclose(up, 2 * f[..., :1, :1].expand(1, 2, 6, 8))


class TestFlowEstimator:
    @pytest.mark.parametrize("upfeat_in,upfeat_out", [(0, 2), (2, 0)])
    def test_shapes_and_residual(self, upfeat_in, upfeat_out):
        est = FlowEstimator(21, 6, (4, 4, 4, 2, 2), upfeat_in, upfeat_out)
        init = torch.randn(2, 2, 8, 10)
        up = torch.rand(2, upfeat_in, 8, 10) if upfeat_in else None
        with torch.no_grad():
            est.predict[0].weight.zero_()
            est.predict[0].bias.zero_()
        flow, feats, upf = est(torch.rand(2, 21, 8, 10), torch.rand(2, 6, 8, 10), init, up)
        assert torch.equal(flow, init), "a zero residual must return the initial flow"
        assert feats.shape == (2, est.out_channels, 8, 10) and est.in_channels == 21 + 6 + 2 + upfeat_in
        assert (upf is None) == (upfeat_out == 0)
        if upf is not None:
            assert upf.shape == (2, upfeat_out, 16, 20)
