"""fmgeo.essential: the weighted normalised 8-point + IRLS + cheirality pose solve, against analytic geometry."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from kornia.geometry.epipolar import cross_product_matrix

import fmgeo


def _scene(B: int, N: int, seed: int, dtype=torch.float64, rot: float = 0.3, depth=(3.0, 6.0)):
    g = torch.Generator().manual_seed(seed)
    R = fmgeo.axis_angle_to_matrix((torch.rand(B, 3, generator=g, dtype=dtype) - 0.5) * 2 * rot)
    t = torch.nn.functional.normalize(torch.randn(B, 3, generator=g, dtype=dtype), dim=-1)
    xy = (torch.rand(B, N, 2, generator=g, dtype=dtype) - 0.5) * 1.2
    z = depth[0] + (depth[1] - depth[0]) * torch.rand(B, N, 1, generator=g, dtype=dtype)
    X = torch.cat([xy * z, z], dim=-1)
    Y = X @ R.transpose(1, 2) + t[:, None]
    return X[..., :2] / X[..., 2:], Y[..., :2] / Y[..., 2:], R, t


class TestPoseFromCorrespondences:
    @settings(max_examples=15, deadline=None)
    @given(seed=st.integers(0, 10_000), B=st.integers(1, 3))
    def test_exact_on_noise_free_points(self, seed, B):
        x1, x2, R, t = _scene(B, 40, seed)
        R_est, t_est = fmgeo.pose_from_correspondences(x1, x2)
        assert fmgeo.rotation_error_deg(R_est, R).max() < 1e-4
        assert fmgeo.translation_error_deg(t_est, t).max() < 1e-3
        assert torch.allclose(R_est.transpose(1, 2) @ R_est, torch.eye(3, dtype=R.dtype).expand(B, 3, 3), atol=1e-9)
        assert torch.allclose(torch.linalg.det(R_est), torch.ones(B, dtype=R.dtype), atol=1e-9)

    def test_essential_constraint(self):
        x1, x2, _, _ = _scene(2, 30, 1)
        E = fmgeo.essential_from_correspondences(x1, x2)
        assert fmgeo.sampson_distance(x1, x2, E).max() < 1e-16

    def test_irls_rejects_outliers(self):
        x1, x2, R, t = _scene(6, 500, 2, depth=(2.0, 4.0))
        g = torch.Generator().manual_seed(0)
        out = torch.rand(6, 500, generator=g) < 0.3
        bad = x2 + torch.randn(x2.shape, generator=g, dtype=x2.dtype) * 0.2
        x2o = torch.where(out[..., None], bad, x2)
        R1, t1 = fmgeo.pose_from_correspondences(x1, x2o, iterations=1)
        R8, t8 = fmgeo.pose_from_correspondences(x1, x2o, iterations=8, sigma=1e-3)
        assert fmgeo.rotation_error_deg(R8, R).median() < 0.2 * fmgeo.rotation_error_deg(R1, R).median()
        assert fmgeo.rotation_error_deg(R8, R).median() < 1.0

    def test_weights_remove_outliers(self):
        x1, x2, R, t = _scene(2, 200, 3)
        out = torch.zeros(2, 200, dtype=torch.bool)
        out[:, :60] = True
        x2o = torch.where(out[..., None], x2 + 0.3, x2)
        R_est, t_est = fmgeo.pose_from_correspondences(x1, x2o, weights=(~out).double(), iterations=1)
        # Zero weights keep a 1e-6 floor (finite gradients), so the outliers move the result by a hair only.
        assert fmgeo.rotation_error_deg(R_est, R).max() < 1e-2
        assert fmgeo.translation_error_deg(t_est, t).max() < 5e-2
        R_all, _ = fmgeo.pose_from_correspondences(x1, x2o, iterations=1)
        assert fmgeo.rotation_error_deg(R_all, R).min() > 1.0

    def test_pure_rotation_finite_and_rotation_right(self):
        x1, _, R, _ = _scene(3, 60, 4)
        X = torch.cat([x1, torch.ones_like(x1[..., :1])], -1) @ R.transpose(1, 2)
        x2 = X[..., :2] / X[..., 2:]
        w = torch.ones(3, 60, dtype=x1.dtype, requires_grad=True)
        R_est, t_est = fmgeo.pose_from_correspondences(x1, x2, w)
        (R_est.sum() + t_est.sum()).backward()
        assert torch.isfinite(R_est).all() and torch.isfinite(t_est).all() and torch.isfinite(w.grad).all()
        assert fmgeo.rotation_error_deg(R_est, R).max() < 1e-3

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtypes_and_batch(self, dtype):
        x1, x2, R, t = _scene(4, 50, 5, dtype=dtype)
        R_est, t_est = fmgeo.pose_from_correspondences(x1, x2)
        assert R_est.shape == (4, 3, 3) and t_est.shape == (4, 3)
        assert R_est.dtype == dtype and t_est.dtype == dtype
        assert fmgeo.rotation_error_deg(R_est.double(), R.double()).max() < 1e-2

    def test_gradcheck(self):
        x1, x2, _, _ = _scene(1, 12, 6)
        x2 = x2 + 1e-3 * torch.randn(x2.shape, dtype=x2.dtype, generator=torch.Generator().manual_seed(1))
        w = torch.rand(1, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) + 0.5
        w.requires_grad_()
        x1.requires_grad_()

        def f(w, x1):
            R, t = fmgeo.pose_from_correspondences(x1, x2, w, iterations=1)
            return R, t

        assert torch.autograd.gradcheck(f, (w, x1), eps=1e-6, atol=1e-4)

    def test_bad_input(self):
        x1, x2, _, _ = _scene(1, 10, 7)
        with pytest.raises(ValueError, match="at least 8"):
            fmgeo.pose_from_correspondences(x1[:, :5], x2[:, :5])
        with pytest.raises(ValueError, match="same shape"):
            fmgeo.pose_from_correspondences(x1, x2[:, :9])
        with pytest.raises(ValueError, match="weights"):
            fmgeo.pose_from_correspondences(x1, x2, torch.ones(1, 3))
        with pytest.raises(ValueError, match="x1"):
            fmgeo.pose_from_correspondences(x1[0], x2)


class TestPoseFromFlow:
    def test_rigid_flow_gives_the_pose(self):
        B, H, W = 2, 24, 32
        K = torch.tensor([[[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]], dtype=torch.float64).expand(B, 3, 3)
        R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.02, -0.05, 0.01], [0.0, 0.1, -0.03]], dtype=torch.float64))
        t = torch.nn.functional.normalize(torch.tensor([[1.0, 0.2, 0.1], [-0.3, 0.1, 1.0]], dtype=torch.float64), dim=-1)
        yy, xx = torch.meshgrid(torch.linspace(0, 1, H, dtype=torch.float64), torch.linspace(0, 1, W, dtype=torch.float64),
                                indexing="ij")
        depth = (4.0 + 2.0 * xx + torch.sin(6 * yy))[None, None].expand(B, 1, H, W)
        flow = fmgeo.rigid_flow(depth, K, R, t * 0.5)
        R_est, t_est = fmgeo.pose_from_flow(flow, K)
        assert fmgeo.rotation_error_deg(R_est, R).max() < 1e-4
        assert fmgeo.translation_error_deg(t_est, t).max() < 1e-3
        # every third pixel: the same pose from the pixels at their true coordinates
        weights = torch.rand(B, 1, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) + 0.5
        R_s, t_s = fmgeo.pose_from_flow(flow, K, weights, stride=3)
        assert fmgeo.rotation_error_deg(R_s, R).max() < 1e-4
        assert fmgeo.translation_error_deg(t_s, t).max() < 1e-3
        with pytest.raises(ValueError, match="stride"):
            fmgeo.pose_from_flow(flow, K, stride=0)

    def test_stride_uses_the_strided_pixels_only(self):
        """Corrupting every pixel the stride skips changes nothing."""
        B, H, W = 1, 24, 32
        K = torch.tensor([[[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]], dtype=torch.float64)
        R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.02, -0.05, 0.01]], dtype=torch.float64))
        t = torch.tensor([[0.3, 0.0, 0.1]], dtype=torch.float64)
        depth = torch.linspace(3, 6, H * W, dtype=torch.float64).reshape(1, 1, H, W)
        flow = fmgeo.rigid_flow(depth, K, R, t)
        bad = flow + 7.0
        bad[..., ::2, ::2] = flow[..., ::2, ::2]
        R1, t1 = fmgeo.pose_from_flow(flow, K, stride=2)
        R2, t2 = fmgeo.pose_from_flow(bad, K, stride=2)
        assert torch.allclose(R1, R2, atol=1e-9) and torch.allclose(t1, t2, atol=1e-9)

    def test_bad_shapes(self):
        K = torch.eye(3)[None]
        with pytest.raises(ValueError, match="flow"):
            fmgeo.pose_from_flow(torch.zeros(1, 3, 8, 8), K)
        with pytest.raises(ValueError, match="weights"):
            fmgeo.pose_from_flow(torch.zeros(1, 2, 8, 8), K, torch.ones(1, 8, 8))
        with pytest.raises(ValueError, match="K"):
            fmgeo.pose_from_flow(torch.zeros(1, 2, 8, 8), torch.eye(3))


class TestPoseFromFlowInit:
    """``init``: the Sampson steps start from a given pose (a motion prior) instead of the 8-point."""

    @staticmethod
    def _forward_flow(B=2, H=24, W=40, dtype=torch.float64):
        K = torch.tensor([[[28.0, 0, 19.5], [0, 28.0, 11.5], [0, 0, 1]]], dtype=dtype).expand(B, 3, 3)
        R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.01, -0.03, 0.0], [-0.02, 0.02, 0.01]], dtype=dtype))
        t = torch.nn.functional.normalize(torch.tensor([[0.05, 0.02, -1.0], [-0.1, 0.0, -1.0]], dtype=dtype), dim=-1)
        yy, xx = torch.meshgrid(torch.linspace(0, 1, H, dtype=dtype), torch.linspace(0, 1, W, dtype=dtype),
                                indexing="ij")
        depth = (5.0 + 10.0 * (1 - yy) + 3.0 * torch.sin(5 * xx))[None, None].expand(B, 1, H, W)
        return fmgeo.rigid_flow(depth, K, R, t * 0.8), K, R, t

    def _init(self, B, dtype, z):
        return (torch.eye(3, dtype=dtype).expand(B, 3, 3), torch.tensor([0.0, 0.0, z], dtype=dtype).expand(B, 3))

    @pytest.mark.parametrize("z", [-1.0, 1.0])
    def test_forward_start_converges_to_the_truth_either_sign(self, z):
        """From forward (or backward: the cheirality choice picks the sign) motion, the steps reach the true pose."""
        flow, K, R, t = self._forward_flow()
        R_est, t_est = fmgeo.pose_from_flow(flow, K, refine_steps=8, init=self._init(2, flow.dtype, z))
        assert fmgeo.rotation_error_deg(R_est, R).max() < 1e-3
        assert fmgeo.translation_error_deg(t_est, t).max() < 1e-2

    def test_it_is_the_start(self):
        """One step from the truth stays there; one step from a far start does not reach it (the start is used)."""
        flow, K, R, t = self._forward_flow()
        R1, t1 = fmgeo.pose_from_flow(flow, K, refine_steps=1, init=(R, t))
        assert fmgeo.translation_error_deg(t1, t).max() < 1e-6
        far = (torch.eye(3, dtype=flow.dtype).expand(2, 3, 3),
               torch.tensor([1.0, 0.0, 0.0], dtype=flow.dtype).expand(2, 3))
        _, t_far = fmgeo.pose_from_flow(flow, K, refine_steps=1, init=far)
        assert fmgeo.translation_error_deg(t_far, t).min() > 1.0

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtypes_and_gradients(self, dtype):
        flow, K, R, t = self._forward_flow(dtype=dtype)
        flow = flow.clone().requires_grad_(True)
        R_est, t_est = fmgeo.pose_from_flow(flow, K, refine_steps=8, init=self._init(2, dtype, -1.0))
        assert R_est.dtype == t_est.dtype == dtype
        (R_est.sum() + t_est.sum()).backward()
        assert flow.grad is not None and torch.isfinite(flow.grad).all()

    def test_bad_init(self):
        flow, K, _, _ = self._forward_flow()
        good = self._init(2, flow.dtype, -1.0)
        with pytest.raises(ValueError, match="refine_steps"):
            fmgeo.pose_from_flow(flow, K, refine_steps=0, init=good)
        with pytest.raises(ValueError, match="init must be"):
            fmgeo.pose_from_flow(flow, K, refine_steps=4, init=(good[0][:1], good[1]))
        with pytest.raises(ValueError, match="init must be"):
            fmgeo.pose_from_flow(flow, K, refine_steps=4, init=good[1])
        with pytest.raises(ValueError, match="non-finite"):
            fmgeo.pose_from_flow(flow, K, refine_steps=4, init=(good[0], good[1] * float("nan")))
        with pytest.raises(ValueError, match="non-zero"):
            fmgeo.pose_from_flow(flow, K, refine_steps=4, init=(good[0], good[1] * 0))


class TestRefinePoseSampson:
    def test_reduces_the_error_under_noise(self):
        x1, x2, R, t = _scene(6, 400, 11, depth=(2.0, 5.0))
        g = torch.Generator().manual_seed(3)
        x2n = x2 + torch.randn(x2.shape, generator=g, dtype=x2.dtype) * 3e-3
        R0, t0 = fmgeo.pose_from_correspondences(x1, x2n)
        R1, t1 = fmgeo.pose_from_correspondences(x1, x2n, refine_steps=8)
        e0 = fmgeo.rotation_error_deg(R0, R).median() + fmgeo.translation_error_deg(t0, t).median()
        e1 = fmgeo.rotation_error_deg(R1, R).median() + fmgeo.translation_error_deg(t1, t).median()
        assert e1 < 0.7 * e0, (e0, e1)

    def test_fixed_point_at_the_truth(self):
        x1, x2, R, t = _scene(2, 60, 12)
        R1, t1 = fmgeo.refine_pose_sampson(x1, x2, R, t, steps=3)
        assert fmgeo.rotation_error_deg(R1, R).max() < 1e-5 and fmgeo.translation_error_deg(t1, t).max() < 1e-4
        assert torch.allclose(R1.transpose(1, 2) @ R1, torch.eye(3, dtype=R.dtype).expand(2, 3, 3), atol=1e-9)

    def test_converges_from_a_perturbed_start(self):
        x1, x2, R, t = _scene(3, 100, 13)
        Rp = fmgeo.axis_angle_to_matrix(torch.full((3, 3), 0.02, dtype=R.dtype)) @ R
        tp = torch.nn.functional.normalize(t + 0.1, dim=-1)
        R1, t1 = fmgeo.refine_pose_sampson(x1, x2, Rp, tp, steps=10)
        assert fmgeo.rotation_error_deg(R1, R).max() < 1e-3 and fmgeo.translation_error_deg(t1, t).max() < 1e-2

    def test_gradients_finite(self):
        x1, x2, R, t = _scene(2, 40, 14)
        w = torch.ones(2, 40, dtype=x1.dtype, requires_grad=True)
        x2n = (x2 + 1e-3).requires_grad_()
        R1, t1 = fmgeo.pose_from_correspondences(x1, x2n, w, refine_steps=4)
        (R1.sum() + t1.sum()).backward()
        assert torch.isfinite(w.grad).all() and torch.isfinite(x2n.grad).all()

    def test_implicit_grad_same_values_and_the_gradient_of_the_optimum(self):
        # at a converged solution the one-step (implicit-function) gradient equals the unrolled one
        x1, x2, R, t = _scene(3, 200, 15, depth=(2.0, 5.0))
        g = torch.Generator().manual_seed(4)
        x2n = (x2 + torch.randn(x2.shape, generator=g, dtype=x2.dtype) * 2e-3).requires_grad_()
        w = torch.rand(3, 200, generator=g, dtype=x1.dtype).add(0.5).requires_grad_()
        probe_R = torch.randn(3, 3, 3, generator=g, dtype=x1.dtype)
        probe_t = torch.randn(3, 3, generator=g, dtype=x1.dtype)
        out = {}
        for implicit in (False, True):
            R1, t1 = fmgeo.pose_from_correspondences(x1, x2n, w, refine_steps=12, implicit_grad=implicit)
            gx, gw = torch.autograd.grad((R1 * probe_R).sum() + (t1 * probe_t).sum(), (x2n, w))
            out[implicit] = (R1.detach(), t1.detach(), gx, gw)
        assert torch.allclose(out[False][0], out[True][0], atol=1e-12)
        assert torch.allclose(out[False][1], out[True][1], atol=1e-12)
        for a, b in zip(out[False][2:], out[True][2:]):
            assert torch.isfinite(b).all()
            assert (a - b).norm() < 0.01 * a.norm(), ((a - b).norm(), a.norm())

    def test_the_sign_after_the_steps_is_the_cheirality_choice(self):
        # the Sampson error does not see the sign of t: far scenes (parallax about 1 deg) under noise once ended the
        # steps with most points behind the cameras (10 of 320 problems here); the sign is now re-chosen after them
        def in_front(x1, x2, R, t):
            h1, h2 = torch.cat([x1, torch.ones_like(x1[..., :1])], -1), torch.cat([x2, torch.ones_like(x2[..., :1])], -1)
            Rx = h1 @ R.transpose(1, 2)
            a, b = torch.cross(h2, Rx, dim=-1), torch.cross(h2, t[:, None].expand_as(Rx), dim=-1)
            d1 = -(a * b).sum(-1) / (a * a).sum(-1)
            return ((d1 > 0) & (d1 * Rx[..., 2] + t[:, None, 2] > 0)).double().mean(-1)

        flipped = 0
        for seed in range(40):
            x1, x2, R, t = _scene(8, 200, seed, depth=(40.0, 120.0))
            g = torch.Generator().manual_seed(seed)
            x2n = x2 + torch.randn(x2.shape, generator=g, dtype=x2.dtype) * 5e-3
            R1, t1 = fmgeo.pose_from_correspondences(x1, x2n, refine_steps=8)
            flipped += int((in_front(x1, x2n, R1, -t1) > in_front(x1, x2n, R1, t1)).sum())
        assert flipped == 0

    def test_refine_alone_keeps_a_reversed_sign_and_motion_from_essential_restores_it(self):
        # documented: refine_pose_sampson does not see the sign; motion_from_essential of [t]_x R chooses it
        x1, x2, R, t = _scene(4, 100, 5)
        R1, t1 = fmgeo.refine_pose_sampson(x1, x2, R, -t, steps=5)
        assert torch.allclose(t1, -t, atol=1e-6)
        R2, t2 = fmgeo.motion_from_essential(cross_product_matrix(t1) @ R1, x1, x2)
        assert torch.allclose(t2, t, atol=1e-6) and torch.allclose(R2, R, atol=1e-6)

    def test_the_sign_choice_keeps_the_gradient(self):
        x1, x2, R, t = _scene(2, 60, 16, depth=(40.0, 120.0))
        x2n = (x2 + 5e-3).requires_grad_()
        R1, t1 = fmgeo.pose_from_correspondences(x1, x2n, refine_steps=4, implicit_grad=True)
        (R1.sum() + t1.sum()).backward()
        assert torch.isfinite(x2n.grad).all() and x2n.grad.abs().sum() > 0

    def test_implicit_grad_records_one_step(self):
        # the implicit gradient does not depend on the starting pose: it is the gradient of the optimum
        x1, x2, R, t = _scene(2, 100, 16)
        x2n = (x2 + 1e-3).requires_grad_()
        Rp = fmgeo.axis_angle_to_matrix(torch.full((2, 3), 0.01, dtype=R.dtype)) @ R
        grads = []
        for R0 in (R, Rp):
            R0 = R0.clone().requires_grad_()
            R1, t1 = fmgeo.refine_pose_sampson(x1, x2n, R0, t, steps=10, implicit_grad=True)
            gx, gR0 = torch.autograd.grad(R1.sum() + t1.sum(), (x2n, R0), allow_unused=True)
            assert gR0 is None or gR0.abs().max() == 0
            grads.append(gx)
        assert torch.allclose(grads[0], grads[1], rtol=1e-4, atol=1e-8)


class TestTraceableSolvers:
    """The plain-op solvers the essential solve and its refinement trace for ONNX (which has no factorisation,
    eigensolver or linear solve) against torch.linalg, on the nearly singular 9x9 matrices the 8-point makes."""

    @staticmethod
    def _nearly_singular(seed: int = 5):
        g = torch.Generator().manual_seed(seed)
        A = torch.randn(6, 9, 40, generator=g, dtype=torch.float64)
        U, S, _ = torch.linalg.svd(A @ A.transpose(1, 2))
        S[:, -1] *= 10.0 ** -torch.arange(6, dtype=torch.float64)  # smallest eigenvalue 1 .. 1e-5 of its size
        M = U @ torch.diag_embed(S) @ U.transpose(1, 2)
        return (M + M.transpose(1, 2)) / 2, g

    def test_cholesky_and_lower_inverse(self):
        from fmgeo.essential import _cholesky_traceable, _lower_inverse_traceable

        M, _ = self._nearly_singular()
        L = _cholesky_traceable(M)
        torch.testing.assert_close(L, torch.linalg.cholesky(M), rtol=0, atol=1e-10)
        torch.testing.assert_close(_lower_inverse_traceable(L) @ L, torch.eye(9, dtype=torch.float64).expand(6, 9, 9),
                                   rtol=0, atol=1e-9)

    def test_smallest_eigenvector_is_eighs(self):
        from fmgeo.essential import _smallest_eigvec_traceable

        M, _ = self._nearly_singular()
        v = _smallest_eigvec_traceable(M)[1:]  # converged where the eigenvalue stands apart: eigh's, up to sign
        ref = torch.linalg.eigh(M[1:]).eigenvectors[..., 0]
        torch.testing.assert_close(v * (v * ref).sum(-1, keepdim=True).sign(), ref, rtol=0, atol=1e-8)

    def test_smallest_eigenvector_with_close_eigenvalues(self):
        """The two smallest eigenvalues 0.8 apart (an 8-point of few, nearly degenerate points): the default
        squarings converge where 12 plain inverse-iteration steps were 0.8^12 = 7% off."""
        from fmgeo.essential import _smallest_eigvec_traceable

        g = torch.Generator().manual_seed(3)
        Q, _ = torch.linalg.qr(torch.randn(4, 9, 9, generator=g, dtype=torch.float64))
        lam = torch.tensor([1.0, 1.25, 3, 5, 8, 13, 21, 34, 55], dtype=torch.float64)
        M = Q @ torch.diag_embed(lam.expand(4, 9)) @ Q.transpose(1, 2)
        ref = Q[..., 0]
        v = _smallest_eigvec_traceable(M)
        torch.testing.assert_close(v * (v * ref).sum(-1, keepdim=True).sign(), ref, rtol=0, atol=1e-5)
        old = _smallest_eigvec_traceable(M, iterations=12, squarings=0)  # the former solver: not converged
        assert float((old * (old * ref).sum(-1, keepdim=True).sign() - ref).abs().max()) > 1e-3

    def test_spd_solve_is_linalg_solve(self):
        from fmgeo.essential import _spd_solve_traceable

        M, g = self._nearly_singular()
        A5 = M[:, :5, :5] + torch.eye(5, dtype=torch.float64)
        b = torch.randn(6, 5, generator=g, dtype=torch.float64)
        torch.testing.assert_close(_spd_solve_traceable(A5, b), torch.linalg.solve(A5, b), rtol=1e-10, atol=1e-12)

    @pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
    def test_traced_solve_equals_eager(self):
        """The pose a trace of the solve computes (the traceable solvers) is the eager one (eigh, linalg.solve)."""
        x1, x2, _, _ = _scene(2, 60, 21)
        x2 = x2 + 1e-3 * torch.randn(x2.shape, generator=torch.Generator().manual_seed(2), dtype=x2.dtype)
        R0, t0 = fmgeo.pose_from_correspondences(x1, x2)
        traced = torch.jit.trace(fmgeo.pose_from_correspondences, (x1, x2), check_trace=False)
        R1, t1 = traced(x1, x2)
        torch.testing.assert_close(R1, R0, rtol=0, atol=1e-8)
        torch.testing.assert_close(t1, t0, rtol=0, atol=1e-8)
