"""Tests for fmgeo.fundamental: F from a relative pose, dense epipolar lines."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings

import fmgeo

from ._scenes import DT, Scene, make_K, random_scene, scenes

SETTINGS = settings(max_examples=30, deadline=None)


def _correspondences(s: Scene):
    """Source pixels (N, 2) and their rigid-motion matches in the target (N, 2), valid only."""
    flow, valid = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t, return_valid=True)
    x = fmgeo.pixel_grid(s.H, s.W, dtype=DT)
    m = valid[0, 0].flatten()
    src = x[0].flatten(1).T[m]
    tgt = (x + flow)[0].flatten(1).T[m]
    return src, tgt


class TestFundamentalFromPose:
    @SETTINGS
    @given(scenes())
    def test_rank2_and_epipoles(self, s):
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        sv = torch.linalg.svdvals(F[0])
        assert sv[2] / sv[0] < 1e-12, f"F is not rank 2: singular values {sv.tolist()}"
        # Source epipole = projection of the target centre C = -R^T t; target epipole = K t.
        e_src = s.K[0] @ (-(s.R[0].T @ s.t[0]))
        e_tgt = s.K[0] @ s.t[0]
        r1 = (F[0] @ e_src).norm() / (F[0].norm() * e_src.norm())
        r2 = (F[0].T @ e_tgt).norm() / (F[0].norm() * e_tgt.norm())
        assert r1 < 1e-12 and r2 < 1e-12, f"|F e_src| = {r1}, |F^T e_tgt| = {r2} (relative)"

    @SETTINGS
    @given(scenes())
    def test_epipolar_constraint(self, s):
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)[0]
        src, tgt = _correspondences(s)
        ones = torch.ones(len(src), 1, dtype=DT)
        lines = torch.cat([src, ones], 1) @ F.T
        dist = (torch.cat([tgt, ones], 1) * lines).sum(1).abs() / lines[:, :2].norm(dim=1)
        assert dist.max() < 1e-6, f"matches are up to {dist.max().item()} px off their epipolar lines"

    def test_different_intrinsics(self):
        s = random_scene(4)
        K_tgt = make_K(31.0, 29.0, 6.0, 7.0)
        F = fmgeo.fundamental_from_pose(s.K, K_tgt, s.R, s.t)[0]
        X = fmgeo.unproject_depth(s.depth, s.K)[0].flatten(1)  # (3, N) source points
        x_s = s.K[0] @ X / X[2]
        Xt = s.R[0] @ X + s.t[0][:, None]
        x_t = K_tgt[0] @ Xt / Xt[2]
        res = ((x_t * (F @ x_s)).sum(0).abs() / (F @ x_s)[:2].norm(dim=0)).max().item()
        assert res < 1e-9, f"constraint violated by {res} px with K_src != K_tgt"

    def test_matches_opencv_find_fundamental(self):
        s = random_scene(5, H=20, W=24)
        src, tgt = _correspondences(s)
        F_cv, _ = cv2.findFundamentalMat(src.numpy(), tgt.numpy(), cv2.FM_8POINT)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)[0].numpy()
        F, F_cv = F / np.linalg.norm(F), F_cv / np.linalg.norm(F_cv)
        err = min(np.abs(F - F_cv).max(), np.abs(F + F_cv).max())
        assert err < 1e-6, f"F differs from cv2.findFundamentalMat by {err} (unit Frobenius norm, up to sign)"

    @pytest.mark.parametrize("B", [1, 3])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_shape_dtype_broadcast(self, B, dtype):
        s = random_scene(6, B=B, dtype=dtype)
        F = fmgeo.fundamental_from_pose(s.K[:1], s.K, s.R, s.t)
        assert F.shape == (B, 3, 3) and F.dtype == dtype

    def test_zero_translation_gives_zero(self):
        s = random_scene(7)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, torch.zeros(1, 3, dtype=DT))
        assert torch.equal(F, torch.zeros_like(F))

    def test_gradcheck(self):
        s = random_scene(8, B=2)
        R = s.R.clone().requires_grad_()
        t = s.t.clone().requires_grad_()
        K = s.K.clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda K, R, t: fmgeo.fundamental_from_pose(K, K, R, t), (K, R, t))

    def test_bad_input(self):
        s = random_scene(9, B=2)
        with pytest.raises(ValueError, match="K_src"):
            fmgeo.fundamental_from_pose(torch.zeros(2, 3, 3, dtype=DT), s.K, s.R, s.t)
        with pytest.raises(ValueError, match="K_tgt"):
            fmgeo.fundamental_from_pose(s.K, s.K[:, :2], s.R, s.t)
        with pytest.raises(ValueError, match="batch"):
            fmgeo.fundamental_from_pose(s.K, s.K, s.R[:1].expand(3, 3, 3), s.t)
        with pytest.raises(ValueError, match="t"):
            fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t[..., None])
        with pytest.raises(ValueError, match="R.*non-finite"):
            fmgeo.fundamental_from_pose(s.K, s.K, s.R * float("inf"), s.t)
        with pytest.raises(ValueError, match="dtype.*K_src: torch.float32"):
            fmgeo.fundamental_from_pose(s.K.float(), s.K, s.R, s.t)


class TestEpipolarLines:
    def test_matches_opencv(self):
        s = random_scene(10, H=6, W=8)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        lines = fmgeo.epipolar_lines(F, 6, 8)
        pts = fmgeo.pixel_grid(6, 8, dtype=DT)[0].flatten(1).T.numpy().reshape(-1, 1, 2)
        ref = cv2.computeCorrespondEpilines(pts, 1, F[0].numpy()).reshape(6, 8, 3)
        ours = lines[0].permute(1, 2, 0).numpy()
        err = min(np.abs(ours - ref).max(), np.abs(ours + ref).max())
        assert err < 1e-9, f"lines differ from cv2.computeCorrespondEpilines by {err}"

    @pytest.mark.parametrize("B", [1, 2])
    def test_unnormalized_is_F_x(self, B):
        s = random_scene(11, B=B)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        lines = fmgeo.epipolar_lines(F, s.H, s.W, normalize=False)
        x = torch.tensor([3.0, 5.0, 1.0], dtype=DT)
        assert lines.shape == (B, 3, s.H, s.W)
        assert torch.allclose(lines[:, :, 5, 3], F @ x), "line at pixel (u=3, v=5) is not F [3, 5, 1]"

    def test_degenerate_is_finite(self):
        lines = fmgeo.epipolar_lines(torch.zeros(1, 3, 3, dtype=DT, requires_grad=True), 3, 4)
        lines.sum().backward()
        assert torch.isfinite(lines).all()

    def test_gradcheck(self):
        s = random_scene(12, H=3, W=4)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t).requires_grad_()
        assert torch.autograd.gradcheck(lambda F: fmgeo.epipolar_lines(F, 3, 4), (F,))

    def test_bad_input(self):
        with pytest.raises(ValueError, match="F"):
            fmgeo.epipolar_lines(torch.zeros(3, 3), 2, 2)
        with pytest.raises(ValueError, match="W"):
            fmgeo.epipolar_lines(torch.zeros(1, 3, 3), 2, 0)
