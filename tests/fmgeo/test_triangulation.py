"""Tests for fmgeo.triangulation: triangulation layer, direct triangulation, rigid flow."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings

import fmgeo

from ._scenes import DT, make_K, random_scene, scenes

SETTINGS = settings(max_examples=30, deadline=None)


class TestRigidFlow:
    @SETTINGS
    @given(scenes())
    def test_matches_explicit_projection(self, s):
        flow, valid = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t, return_valid=True)
        X = fmgeo.unproject_depth(s.depth, s.K).flatten(2)  # (1, 3, N)
        Xt = (s.R @ X + s.t[..., None]).transpose(1, 2)
        uv = fmgeo.project_points(Xt, s.K).transpose(1, 2).reshape(1, 2, s.H, s.W)
        ref = uv - fmgeo.pixel_grid(s.H, s.W, dtype=DT)
        in_front = (Xt[..., 2] > 0).reshape(1, 1, s.H, s.W)
        assert torch.equal(valid, in_front), "valid must be exactly the points in front of the target camera"
        err = ((flow - ref) * valid).abs().max().item()
        assert err < 1e-9, f"rigid flow differs from explicit projection by {err} px"

    @SETTINGS
    @given(scenes())
    def test_lands_on_epipolar_lines(self, s):
        flow, valid = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t, return_valid=True)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        lines = fmgeo.epipolar_lines(F, s.H, s.W)
        p = fmgeo.pixel_grid(s.H, s.W, dtype=DT) + flow
        dist = ((lines[:, :2] * p).sum(1, keepdim=True) + lines[:, 2:]).abs() * valid
        assert dist.max() < 1e-6, f"rigid flow is {dist.max().item()} px off the epipolar lines"

    def test_invalid_depth_and_behind_camera(self):
        s = random_scene(1)
        depth = s.depth.clone()
        depth[0, 0, 0, 0] = 0.0
        depth[0, 0, 1, 1] = -3.0
        t = torch.tensor([[0.0, 0.0, -100.0]], dtype=DT)  # target far behind: every point behind it
        flow, valid = fmgeo.rigid_flow(depth, s.K, s.R, s.t, return_valid=True)
        assert not valid[0, 0, 0, 0] and not valid[0, 0, 1, 1] and torch.equal(flow[0, :, 0, 0], torch.zeros(2,
                                                                                                           dtype=DT))
        flow, valid = fmgeo.rigid_flow(depth, s.K, torch.eye(3, dtype=DT)[None], t, return_valid=True)
        assert not valid.any() and torch.equal(flow, torch.zeros_like(flow))

    def test_zero_translation_is_homography(self):
        s = random_scene(2)
        flow = fmgeo.rigid_flow(s.depth, s.K, s.R, torch.zeros(1, 3, dtype=DT))
        flow2 = fmgeo.rigid_flow(s.depth * 7, s.K, s.R, torch.zeros(1, 3, dtype=DT))
        assert torch.allclose(flow, flow2), "pure rotation flow must not depend on depth"

    @pytest.mark.parametrize("B", [1, 3])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_shape_dtype(self, B, dtype):
        s = random_scene(3, B=B, dtype=dtype)
        flow = fmgeo.rigid_flow(s.depth, s.K[:1], s.R, s.t)
        assert flow.shape == (B, 2, s.H, s.W) and flow.dtype == dtype

    def test_gradcheck(self):
        s = random_scene(4, H=3, W=4)
        args = (s.depth.requires_grad_(), s.r.clone().requires_grad_(), s.t.clone().requires_grad_())
        assert torch.autograd.gradcheck(
            lambda d, r, t: fmgeo.rigid_flow(d, s.K, fmgeo.axis_angle_to_matrix(r), t), args)

    def test_bad_input(self):
        s = random_scene(5)
        with pytest.raises(ValueError, match="depth"):
            fmgeo.rigid_flow(s.depth[:, 0], s.K, s.R, s.t)
        with pytest.raises(ValueError, match="K"):
            fmgeo.rigid_flow(s.depth, s.K * 0, s.R, s.t)
        with pytest.raises(ValueError, match="batch"):
            fmgeo.rigid_flow(s.depth.expand(2, -1, -1, -1), s.K, s.R.expand(3, 3, 3), s.t)
        with pytest.raises(ValueError, match="depth.*non-finite"):
            fmgeo.rigid_flow(s.depth * float("nan"), s.K, s.R, s.t)


class TestTriangulationLayer:
    @SETTINGS
    @given(scenes())
    def test_linear_constraint_with_true_depth(self, s):
        flow, valid = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t, return_valid=True)
        tri = fmgeo.triangulation_layer(flow, s.K, s.R, s.t)
        p, a, b = tri[:, :2], tri[:, 2:5], tri[:, 5:8]
        lhs = p * (a[:, 2:] * s.depth + b[:, 2:])
        rhs = a[:, :2] * s.depth + b[:, :2]
        rel = ((lhs - rhs).abs() / (rhs.abs() + 1)) * valid
        assert rel.max() < 1e-9, f"(x+w)(a3 d + b3) = a d + b violated by {rel.max().item()} (relative)"

    def test_channels(self):
        s = random_scene(6, B=2)
        flow = torch.randn(2, 2, s.H, s.W, dtype=DT)
        tri = fmgeo.triangulation_layer(flow, s.K, s.R, s.t)
        assert tri.shape == (2, 8, s.H, s.W)
        x = torch.tensor([2.0, 3.0, 1.0], dtype=DT)
        M = s.K @ s.R @ torch.linalg.inv(s.K)
        assert torch.allclose(tri[:, :2, 3, 2], x[:2] + flow[:, :, 3, 2]), "channels 0-1 must be x + w"
        assert torch.allclose(tri[:, 2:5, 3, 2], M @ x), "channels 2-4 must be K R K^-1 [x, 1]"
        assert torch.allclose(tri[:, 5:8, 3, 2], (s.K @ s.t[..., None])[..., 0]), "channels 5-7 must be K t"

    def test_gradcheck(self):
        s = random_scene(7, H=3, W=3)
        flow = torch.randn(1, 2, 3, 3, dtype=DT, requires_grad=True)
        K = s.K.clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda w, K: fmgeo.triangulation_layer(w, K, s.R, s.t), (flow, K))

    def test_bad_input(self):
        s = random_scene(8)
        with pytest.raises(ValueError, match="flow"):
            fmgeo.triangulation_layer(torch.zeros(1, 2, 3), s.K, s.R, s.t)
        with pytest.raises(ValueError, match="R"):
            fmgeo.triangulation_layer(torch.zeros(1, 2, 3, 3, dtype=DT), s.K, s.R[:, :2], s.t)


class TestTriangulateDepth:
    @SETTINGS
    @given(scenes())
    def test_recovers_true_depth(self, s):
        flow, vis = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t, return_valid=True)
        depth, valid = fmgeo.triangulate_depth(flow, s.K, s.R, s.t, min_parallax_deg=0.5)
        # rigid_flow's 0 at a pixel behind the target camera is a placeholder, not an observation: a zero flow can
        # triangulate in front of both cameras (hypothesis found such a scene), so no claim is made there; a real
        # observation of a point behind the target is test_point_behind_the_target_is_invalid's.
        rel = ((depth - s.depth).abs() / s.depth)[valid & vis]
        if rel.numel():
            assert rel.max() < 1e-6, f"triangulated depth is off by {rel.max().item():.3g} (relative)"
        assert torch.equal(depth[~valid], torch.zeros_like(depth[~valid])), "invalid pixels must have depth 0"
        # Every visible pixel with a clear parallax (> 2 deg) must be valid.
        X = fmgeo.unproject_depth(s.depth, s.K)
        C = -(s.R.transpose(1, 2) @ s.t[..., None]).reshape(1, 3, 1, 1)
        Y = X - C
        par = torch.rad2deg(torch.atan2(torch.linalg.cross(X, Y, dim=1).norm(dim=1, keepdim=True),
                                        (X * Y).sum(1, keepdim=True)))
        missing = (vis & (par > 2.0) & ~valid).sum().item()
        assert missing == 0, f"{missing} pixels with parallax > 2 deg are marked invalid"

    def test_point_behind_the_target_is_invalid(self):
        """The flow to where a point behind the target camera projects triangulates to that point, with a
        negative target depth: invalid."""
        s = random_scene(11, H=6, W=8)
        t = torch.tensor([[0.0, 0.0, -20.0]], dtype=DT)  # the target 20 units ahead: every point (2-8) is behind it
        X = fmgeo.unproject_depth(s.depth, s.K)  # (1, 3, H, W)
        Xt = torch.einsum("bij,bjhw->bihw", s.R, X) + t[:, :, None, None]
        assert bool((Xt[:, 2] < 0).all())
        p = torch.einsum("bij,bjhw->bihw", s.K, Xt)
        flow = p[:, :2] / p[:, 2:] - fmgeo.pixel_grid(6, 8, dtype=DT)
        depth, valid = fmgeo.triangulate_depth(flow, s.K, s.R, t, min_parallax_deg=0.0)
        assert not bool(valid.any()), f"{int(valid.sum())} pixels behind the target camera marked valid"
        assert bool((depth == 0).all())

    def test_matches_opencv_triangulate_points(self):
        s = random_scene(9, H=6, W=8)
        flow = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t)
        flow = flow + 0.3 * torch.randn(flow.shape, generator=torch.Generator().manual_seed(0), dtype=DT)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        flow = fmgeo.regularize_flow(flow, F)  # on the line, both solvers have the same exact answer
        depth, valid = fmgeo.triangulate_depth(flow, s.K, s.R, s.t)
        K = s.K[0].numpy()
        P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
        P2 = K @ np.hstack([s.R[0].numpy(), s.t[0].numpy()[:, None]])
        x = fmgeo.pixel_grid(6, 8, dtype=DT)
        pts1 = x[0].flatten(1).numpy()
        pts2 = (x + flow)[0].flatten(1).numpy()
        Xh = cv2.triangulatePoints(P1, P2, pts1, pts2)
        z = (Xh[2] / Xh[3]).reshape(6, 8)
        m = valid[0, 0].numpy()
        assert m.sum() > 20, f"only {m.sum()} valid pixels"
        err = np.abs(depth[0, 0].numpy()[m] - z[m]) / z[m]
        assert err.max() < 1e-6, f"differs from cv2.triangulatePoints by {err.max():.3g} (relative)"

    def test_degenerate_inputs(self):
        K = make_K(10.0, 10.0, 4.0, 3.0)
        eye = torch.eye(3, dtype=DT)[None]
        flow = torch.randn(1, 2, 6, 8, dtype=DT, requires_grad=True)
        # t = 0 (pure rotation): nothing is triangulable.
        for R in (eye, fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, 0.1, 0.0]], dtype=DT))):
            t = torch.zeros(1, 3, dtype=DT, requires_grad=True)
            depth, valid = fmgeo.triangulate_depth(flow, K, R, t)
            depth.sum().backward()
            assert not valid.any() and torch.equal(depth, torch.zeros_like(depth))
            assert torch.isfinite(flow.grad).all() and torch.isfinite(t.grad).all()
        # Forward motion: the epipole pixel (4, 3) is invalid, far-from-epipole pixels are valid.
        depth_gt = torch.full((1, 1, 6, 8), 5.0, dtype=DT)
        t = torch.tensor([[0.0, 0.0, 1.0]], dtype=DT)
        f = fmgeo.rigid_flow(depth_gt, K, eye, t).requires_grad_()
        depth, valid = fmgeo.triangulate_depth(f, K, eye, t)
        depth.sum().backward()
        assert not valid[0, 0, 3, 4] and valid[0, 0, 0, 0], "epipole must be invalid, the corner valid"
        assert torch.isfinite(f.grad).all()

    def test_behind_camera_invalid(self):
        # Points behind the source camera (z = -5) but in front of the target (t_z = 10): the exact solution
        # d = -5 must be rejected.
        K = make_K(10.0, 10.0, 3.5, 2.5)
        R, t = torch.eye(3, dtype=DT)[None], torch.tensor([[2.0, 0.0, 10.0]], dtype=DT)
        X = fmgeo.unproject_depth(torch.full((1, 1, 6, 8), -5.0, dtype=DT), K).flatten(2) + t[..., None]
        flow = fmgeo.project_points(X.transpose(1, 2), K).transpose(1, 2).reshape(1, 2, 6, 8)
        flow = flow - fmgeo.pixel_grid(6, 8, dtype=DT)
        depth, valid = fmgeo.triangulate_depth(flow, K, R, t, min_parallax_deg=0.0)
        assert not valid.any(), f"{valid.sum().item()} pixels behind the source camera are marked valid"
        assert torch.equal(depth, torch.zeros_like(depth))
        # In front of the source (z = 5) but behind the target (t_z = -10): also rejected.
        t = torch.tensor([[2.0, 0.0, -10.0]], dtype=DT)
        X = fmgeo.unproject_depth(torch.full((1, 1, 6, 8), 5.0, dtype=DT), K).flatten(2) + t[..., None]
        flow = fmgeo.project_points(X.transpose(1, 2), K).transpose(1, 2).reshape(1, 2, 6, 8)
        flow = flow - fmgeo.pixel_grid(6, 8, dtype=DT)
        depth, valid = fmgeo.triangulate_depth(flow, K, R, t, min_parallax_deg=0.0)
        assert not valid.any(), f"{valid.sum().item()} pixels behind the target camera are marked valid"

    def test_threshold_keyword(self):
        s = random_scene(11)
        flow = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t)
        n = [fmgeo.triangulate_depth(flow, s.K, s.R, s.t, min_parallax_deg=a)[1].sum().item() for a in (0, 1, 5)]
        assert n[0] >= n[1] >= n[2], f"valid counts {n} are not monotone in min_parallax_deg"
        with pytest.raises(ValueError, match="min_parallax_deg"):
            fmgeo.triangulate_depth(flow, s.K, s.R, s.t, min_parallax_deg=-1)

    @pytest.mark.parametrize("B", [1, 2])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_shape_dtype(self, B, dtype):
        s = random_scene(12, B=B, dtype=dtype)
        depth, valid = fmgeo.triangulate_depth(fmgeo.rigid_flow(s.depth, s.K, s.R, s.t), s.K, s.R, s.t)
        assert depth.shape == valid.shape == (B, 1, s.H, s.W) and depth.dtype == dtype and valid.dtype == torch.bool
        if dtype == torch.float32:
            rel = ((depth - s.depth).abs() / s.depth)[valid]
            assert rel.max() < 1e-2, f"float32 relative error {rel.max().item()}"

    def test_gradcheck(self):
        s = random_scene(13, H=3, W=4)
        flow = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t).requires_grad_()
        t = s.t.clone().requires_grad_()
        assert fmgeo.triangulate_depth(flow, s.K, s.R, t)[1].all(), "test scene should be fully valid"
        assert torch.autograd.gradcheck(lambda w, t: fmgeo.triangulate_depth(w, s.K, s.R, t)[0], (flow, t))

    def test_bad_input(self):
        s = random_scene(14)
        flow = torch.zeros(1, 2, s.H, s.W, dtype=DT)
        with pytest.raises(ValueError, match="flow.*non-finite"):
            fmgeo.triangulate_depth(flow * math.inf, s.K, s.R, s.t)
        with pytest.raises(ValueError, match="t"):
            fmgeo.triangulate_depth(flow, s.K, s.R, s.t[0])
        with pytest.raises(ValueError, match="same dtype"):
            fmgeo.triangulate_depth(flow.float(), s.K, s.R, s.t)
