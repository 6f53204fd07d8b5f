"""Tests for fmgeo.epipolar: epipolar regularisation of flow and the line-aligned sampling grid."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from kornia.geometry.epipolar import get_closest_point_on_epipolar_line

import fmgeo

from ._scenes import DT, make_K, random_scene, scenes

SETTINGS = settings(max_examples=30, deadline=None)


def _noisy_flow(s, seed, sigma=2.0):
    flow = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t)
    g = torch.Generator().manual_seed(seed)
    return flow + sigma * torch.randn(flow.shape, generator=g, dtype=flow.dtype)


def _signed_dist(lines_unit, pts):
    """Signed distance of (B, 2, H, W) points to unit lines (B, 3, H, W)."""
    return (lines_unit[:, :2] * pts).sum(1) + lines_unit[:, 2]


def _epipole_scene():
    """Forward motion (R = I, t = (0, 0, 1)) with an integer principal point: pixel (4, 3) is the epipole."""
    K = make_K(10.0, 10.0, 4.0, 3.0)
    return K, torch.eye(3, dtype=DT)[None], torch.tensor([[0.0, 0.0, 1.0]], dtype=DT)


class TestRegularizeFlow:
    @SETTINGS
    @given(scenes(), st.integers(0, 10_000))
    def test_on_line_idempotent_and_kornia(self, s, seed):
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        flow = _noisy_flow(s, seed)
        w_r = fmgeo.regularize_flow(flow, F)
        x = fmgeo.pixel_grid(s.H, s.W, dtype=DT)
        lines = fmgeo.epipolar_lines(F, s.H, s.W)
        d = _signed_dist(lines, x + w_r).abs().max().item()
        assert d < 1e-9, f"regularised points are {d} px off their lines"
        again = (fmgeo.regularize_flow(w_r, F) - w_r).abs().max().item()
        assert again < 1e-9, f"not idempotent: second application moves points by {again} px"
        pts1 = x.flatten(2).transpose(1, 2)
        pts2 = (x + flow).flatten(2).transpose(1, 2)
        ref = get_closest_point_on_epipolar_line(pts1, pts2, F).transpose(1, 2).reshape(1, 2, s.H, s.W)
        err = (x + w_r - ref).abs().max().item()
        assert err < 1e-8, f"differs from kornia's get_closest_point_on_epipolar_line by {err} px"

    @SETTINGS
    @given(scenes())
    def test_leaves_rigid_flow_unchanged(self, s):
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        flow, valid = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t, return_valid=True)
        diff = ((fmgeo.regularize_flow(flow, F) - flow) * valid).abs().max().item()
        assert diff < 1e-7, f"on-line flow moved by {diff} px"

    def test_moves_orthogonally(self):
        s = random_scene(1)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        flow = _noisy_flow(s, 0)
        delta = fmgeo.regularize_flow(flow, F) - flow
        lines = fmgeo.epipolar_lines(F, s.H, s.W)
        along = (delta[:, 0] * lines[:, 1] - delta[:, 1] * lines[:, 0]).abs().max().item()
        assert along < 1e-9, f"the correction has a component {along} along the line"

    @pytest.mark.parametrize("B", [1, 3])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_shape_dtype(self, B, dtype):
        s = random_scene(2, B=B, dtype=dtype)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        out = fmgeo.regularize_flow(torch.zeros(B, 2, s.H, s.W, dtype=dtype), F)
        assert out.shape == (B, 2, s.H, s.W) and out.dtype == dtype

    def test_gradcheck(self):
        s = random_scene(3, H=4, W=5)
        flow = _noisy_flow(s, 1).requires_grad_()
        t = s.t.clone().requires_grad_()

        def fn(flow, t):
            return fmgeo.regularize_flow(flow, fmgeo.fundamental_from_pose(s.K, s.K, s.R, t))

        assert torch.autograd.gradcheck(fn, (flow, t))

    def test_zero_translation_keeps_flow_with_finite_grad(self):
        s = random_scene(4, H=4, W=5)
        flow = _noisy_flow(s, 2).requires_grad_()
        t = torch.zeros(1, 3, dtype=DT, requires_grad=True)
        out = fmgeo.regularize_flow(flow, fmgeo.fundamental_from_pose(s.K, s.K, s.R, t))
        out.square().sum().backward()
        assert torch.equal(out, flow), "t = 0 must leave the flow unchanged"
        assert torch.isfinite(flow.grad).all() and torch.isfinite(t.grad).all()

    def test_pixel_at_epipole(self):
        K, R, t = _epipole_scene()
        t = t.requires_grad_()
        flow = torch.full((1, 2, 6, 8), 0.7, dtype=DT, requires_grad=True)
        out = fmgeo.regularize_flow(flow, fmgeo.fundamental_from_pose(K, K, R, t))
        out.sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(flow.grad).all() and torch.isfinite(t.grad).all()
        assert torch.equal(out[0, :, 3, 4], flow[0, :, 3, 4]), "the epipole pixel must keep its flow"

    def test_bad_input(self):
        F = torch.eye(3)[None]
        with pytest.raises(ValueError, match="flow"):
            fmgeo.regularize_flow(torch.zeros(1, 3, 4, 4), F)
        with pytest.raises(ValueError, match="F"):
            fmgeo.regularize_flow(torch.zeros(1, 2, 4, 4), torch.eye(3))
        with pytest.raises(ValueError, match="batch"):
            fmgeo.regularize_flow(torch.zeros(2, 2, 4, 4), F.expand(3, 3, 3))
        with pytest.raises(ValueError, match="flow.*non-finite"):
            fmgeo.regularize_flow(torch.full((1, 2, 4, 4), float("nan")), F)
        with pytest.raises(ValueError, match="same dtype"):
            fmgeo.regularize_flow(torch.zeros(1, 2, 4, 4, dtype=torch.float64), F)


class TestEpipolarDirections:
    def test_directions_are_orthonormal_and_signed(self):
        s = random_scene(5)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        d_par, d_perp = fmgeo.epipolar_directions(F, s.H, s.W)
        lines = fmgeo.epipolar_lines(F, s.H, s.W)
        assert torch.allclose(d_perp, lines[:, :2]), "d_perp must be (e_x, e_y) / norm"
        assert torch.allclose(d_par, torch.stack([lines[:, 1], -lines[:, 0]], 1)), "d_par must be (e_y, -e_x)/norm"

    def test_bad_input(self):
        with pytest.raises(ValueError, match="F"):
            fmgeo.epipolar_directions(torch.zeros(1, 3, 4), 2, 2)


class TestEpipolarGrid:
    @SETTINGS
    @given(scenes(H=6, W=7), st.integers(0, 4), st.integers(0, 3), st.integers(0, 10_000))
    def test_geometry(self, s, h_max, v_max, seed):
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        flow = _noisy_flow(s, seed)
        grid = fmgeo.epipolar_grid(flow, F, h_max, v_max)
        nv = 2 * v_max + 1
        assert grid.shape == (1, (2 * h_max + 1) * nv, 6, 7, 2)
        lines = fmgeo.epipolar_lines(F, 6, 7)
        center = fmgeo.pixel_grid(6, 7, dtype=DT) + fmgeo.regularize_flow(flow, F)
        for h in range(-h_max, h_max + 1):
            for v in range(-v_max, v_max + 1):
                p = grid[:, (h + h_max) * nv + (v + v_max)].permute(0, 3, 1, 2)
                dist = _signed_dist(lines, p)
                err_v = (dist - v).abs().max().item()
                assert err_v < 1e-9, f"sample (h={h}, v={v}) is {dist.abs().max().item()} px from the line, not {v}"
                along = (p - center - v * lines[:, :2]).norm(dim=1)
                err_h = (along - abs(h)).abs().max().item()
                assert err_h < 1e-9, f"sample (h={h}, v={v}) is {along.max().item()} px along the line, not {h}"

    @pytest.mark.parametrize("B", [1, 2])
    def test_h_major_order(self, B):
        s = random_scene(6, B=B)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        g = fmgeo.epipolar_grid(torch.zeros(B, 2, s.H, s.W, dtype=DT), F, 2, 1)
        d_par, d_perp = (d.permute(0, 2, 3, 1) for d in fmgeo.epipolar_directions(F, s.H, s.W))
        assert torch.allclose(g[:, 1] - g[:, 0], d_perp), "consecutive samples must step across the line (v)"
        assert torch.allclose(g[:, 3] - g[:, 0], d_par), "a stride of 2 v_max + 1 must step along the line (h)"

    def test_degenerate_falls_back_to_axes(self):
        K, R, t = _epipole_scene()
        for tt in (t, torch.zeros_like(t)):
            tt = tt.clone().requires_grad_()
            flow = torch.zeros(1, 2, 6, 8, dtype=DT, requires_grad=True)
            g = fmgeo.epipolar_grid(flow, fmgeo.fundamental_from_pose(K, K, R, tt), 1, 1)
            g.square().sum().backward()
            assert torch.isfinite(g).all() and torch.isfinite(flow.grad).all() and torch.isfinite(tt.grad).all()
            pix = g[0, :, 3, 4]  # the epipole pixel (or every pixel when t = 0)
            expect = torch.tensor([[4 + h, 3 + v] for h in (-1, 0, 1) for v in (-1, 0, 1)], dtype=DT)
            assert torch.equal(pix, expect), f"degenerate grid {pix.tolist()} is not the axis-aligned window"

    def test_gradcheck(self):
        s = random_scene(7, H=3, W=4)
        flow = _noisy_flow(s, 3).requires_grad_()
        r = s.r.clone().requires_grad_()
        t = s.t.clone().requires_grad_()

        def fn(flow, r, t):
            F = fmgeo.fundamental_from_pose(s.K, s.K, fmgeo.axis_angle_to_matrix(r), t)
            return fmgeo.epipolar_grid(flow, F, 1, 1)

        assert torch.autograd.gradcheck(fn, (flow, r, t))

    def test_bad_input(self):
        F = torch.eye(3)[None]
        with pytest.raises(ValueError, match="h_max"):
            fmgeo.epipolar_grid(torch.zeros(1, 2, 3, 3), F, -1, 1)
        with pytest.raises(ValueError, match="v_max"):
            fmgeo.epipolar_grid(torch.zeros(1, 2, 3, 3), F, 1, 1.5)
        with pytest.raises(ValueError, match="flow"):
            fmgeo.epipolar_grid(torch.zeros(2, 3, 3), F, 1, 1)
