"""Tests of fmnet.depth: the normalised triangulation-layer inputs, the tri=False input, the encoder and DepthNet's
multi-view behaviour."""

from __future__ import annotations

import pytest
import torch

import fmgeo
from fmnet.depth import DepthEncoder, DepthNet, depth_inputs_from_flow
from tests.fmnet._pair import make_K, render_pair, tiny_config


def _scene(dtype=torch.float64):
    p = render_pair(32, 32, dtype=dtype)
    R, t = p.T_tgt_src[:, 0, :3, :3], p.T_tgt_src[:, 0, :3, 3]
    return p, R, t


class TestDepthInputsFromFlow:
    def test_constraint_holds_after_normalisation(self):
        """With the true flow, pose and depth, x + w ~ a_n d + b_n (a_n = a/|a|, b_n = b/|a|): the normalisation
        keeps the triangulation constraint, so the depth stays determined by the inputs."""
        p, R, t = _scene()
        flow = p.flow[:, 0]
        x = depth_inputs_from_flow(flow, p.K, R, t, tri=True)
        assert x.shape == (1, 10, 32, 32)
        a_n, b_n = x[:, 2:5], x[:, 5:8]
        err = (a_n.norm(dim=1) - 1).abs().max().item()
        assert err < 1e-12, f"a is not unit length (off by {err})"
        target = fmgeo.pixel_grid(32, 32, dtype=torch.float64) + flow
        X = a_n * p.depth + b_n
        res = (X[:, :2] / X[:, 2:3] - target).norm(dim=1)
        assert res.max().item() < 1e-8, f"triangulation constraint violated by {res.max().item()} px"
        # x + w in [-1, 1] grid coordinates, flow normalised the same way.
        xw = fmgeo.normalize_pixels(target.permute(0, 2, 3, 1), 32, 32).permute(0, 3, 1, 2)
        assert torch.allclose(x[:, :2], xw) and torch.allclose(x[:, 8:], flow * 2 / 31)

    def test_scale_invariance_of_b(self):
        p, R, t = _scene()
        x1 = depth_inputs_from_flow(p.flow[:, 0], p.K, R, t)
        x2 = depth_inputs_from_flow(p.flow[:, 0], p.K, R, 2 * t)
        assert torch.allclose(x2[:, 5:8], 2 * x1[:, 5:8]), "b_n must keep the scale of t"

    def test_direct_depth(self):
        p, R, t = _scene()
        x = depth_inputs_from_flow(p.flow[:, 0], p.K, R, t, tri=False, max_tri_depth=100.0)
        assert x.shape == (1, 3, 32, 32)
        d = x[:, :1]
        valid = (p.flow_valid[:, 0] > 0) & (d > 0)
        assert valid.float().mean() > 0.5
        err = ((d - p.depth).abs() / p.depth)[valid].max().item()
        assert err < 1e-6, f"direct depth off by {err} (relative)"
        assert bool((d >= 0).all()) and bool((d <= 100).all())

    def test_direct_depth_zero_translation_is_zero(self):
        p, R, _ = _scene()
        x = depth_inputs_from_flow(p.flow[:, 0], p.K, R, torch.zeros(1, 3, dtype=torch.float64), tri=False)
        assert bool(torch.isfinite(x).all()) and x[:, 0].abs().max() == 0

    def test_gradcheck(self):
        K = make_K(1, 4, 5, dtype=torch.float64)
        R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.02, -0.01, 0.03]], dtype=torch.float64))
        t = torch.tensor([[0.5, 0.1, 0.2]], dtype=torch.float64, requires_grad=True)
        flow = torch.randn(1, 2, 4, 5, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda f, tt: depth_inputs_from_flow(f, K, R, tt), (flow, t))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype):
        p, R, t = _scene(dtype)
        assert depth_inputs_from_flow(p.flow[:, 0], p.K, R, t).dtype == dtype


class TestDepthEncoder:
    @pytest.mark.parametrize("M", [1, 3])
    def test_shapes(self, M):
        codes = DepthEncoder(5, (4, 6, 8, 10, 12))(torch.rand(M, 5, 64, 96))
        assert [tuple(c.shape) for c in codes] == [(M, c, 64 >> lv, 96 >> lv)
                                                   for lv, c in zip(range(1, 6), (4, 6, 8, 10, 12))]


class TestDepthNet:
    def _inputs(self, net, B, N, H=64, W=64, seed=0):
        g = torch.Generator().manual_seed(seed)
        src = torch.rand(B, 3, H, W, generator=g)
        flow = torch.randn(B * N, 2, H // 2, W // 2, generator=g)
        feats = torch.rand(B * N, 7, H // 2, W // 2, generator=g)
        R = fmgeo.axis_angle_to_matrix(0.05 * torch.randn(B, N, 3, generator=g))
        t = torch.nn.functional.normalize(torch.randn(B, N, 3, generator=g), dim=-1)
        return src, flow, feats, make_K(B, H, W), R, t

    @pytest.mark.parametrize("B,N", [(1, 1), (2, 3)])
    def test_shapes(self, B, N):
        net = DepthNet(tiny_config(), 7)
        out = net(*self._inputs(net, B, N))
        assert [tuple(o.shape) for o in out] == [(B, 1, 64 >> lv, 64 >> lv) for lv in (3, 2, 1)]

    def test_identical_views_equal_one_view(self):
        """Mean pooling: N copies of the same pair give the two-view result."""
        torch.manual_seed(0)
        net = DepthNet(tiny_config(), 7)
        src, flow, feats, K, R, t = self._inputs(net, 1, 1)
        one = net(src, flow, feats, K, R, t)
        three = net(src, flow.repeat(3, 1, 1, 1), feats.repeat(3, 1, 1, 1), K, R.repeat(1, 3, 1, 1),
                    t.repeat(1, 3, 1))
        for a, b in zip(one, three):
            err = (a - b).abs().max().item()
            assert err < 1e-5, f"3 identical views differ from 1 view by {err}"

    def test_log_depth_is_clamped(self):
        net = DepthNet(tiny_config(), 7)
        with torch.no_grad():
            for q in net.decoder.predict.parameters():
                q.fill_(1e3)
        out = net(*self._inputs(net, 1, 1))
        m = net.config.depth.max_log_depth
        assert all(bool((o.abs() <= m).all()) for o in out)
        assert bool(torch.isfinite(torch.exp(out[-1])).all())

    def test_input_channels(self):
        assert DepthNet(tiny_config(), 7).in_channels == 8 + 2 + 3 + 4
        assert DepthNet(tiny_config(tri=False), 7).in_channels == 1 + 2 + 3 + 4
