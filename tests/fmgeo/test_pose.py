"""Tests for fmgeo.pose: rotations (axis-angle, quaternions), 4x4 poses, relative poses, pose errors."""

from __future__ import annotations

import math

import cv2
import kornia
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import fmgeo

DT = torch.float64
SETTINGS = settings(max_examples=30, deadline=None)
vec3 = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3)


def _rand_R(B: int, seed: int = 0, dtype=DT) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return fmgeo.axis_angle_to_matrix(torch.randn(B, 3, generator=g, dtype=dtype))


class TestAxisAngleToMatrix:
    @SETTINGS
    @given(vec3)
    def test_matches_opencv_rodrigues(self, r):
        R = fmgeo.axis_angle_to_matrix(torch.tensor(r, dtype=DT))
        ref = cv2.Rodrigues(np.array(r, dtype=np.float64))[0]
        err = np.abs(R.numpy() - ref).max()
        assert err < 1e-12, f"differs from cv2.Rodrigues by {err} for r = {r}"

    @pytest.mark.parametrize("shape", [(3,), (2, 3), (2, 4, 3)])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_shape_and_orthonormal(self, shape, dtype):
        R = fmgeo.axis_angle_to_matrix(torch.randn(shape, dtype=dtype))
        assert R.shape == shape[:-1] + (3, 3) and R.dtype == dtype
        eye = torch.eye(3, dtype=dtype)
        err = (R.transpose(-2, -1) @ R - eye).abs().max().item()
        assert err < (1e-5 if dtype == torch.float32 else 1e-12), f"R^T R - I = {err}"

    @pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-4, 0.5, 3.0])
    def test_gradcheck_including_zero(self, scale):
        r = (torch.tensor([[0.3, -0.5, 0.8]], dtype=DT) * scale).requires_grad_()
        assert torch.autograd.gradcheck(fmgeo.axis_angle_to_matrix, (r,))

    def test_small_angle_branch_is_continuous(self):
        # Both sides of the Taylor threshold agree with the closed form to float64 accuracy.
        for th in (9.9e-4, 1.01e-3):
            r = torch.tensor([th, 0.0, 0.0], dtype=DT)
            ref = cv2.Rodrigues(r.numpy())[0]
            err = np.abs(fmgeo.axis_angle_to_matrix(r).numpy() - ref).max()
            assert err < 1e-15, f"theta = {th}: error {err}"

    def test_bad_input(self):
        with pytest.raises(ValueError, match="r"):
            fmgeo.axis_angle_to_matrix(torch.zeros(2, 4))
        with pytest.raises(ValueError, match="non-finite"):
            fmgeo.axis_angle_to_matrix(torch.tensor([float("nan"), 0.0, 0.0]))


class TestMatrixToAxisAngle:
    @SETTINGS
    @given(vec3)
    def test_roundtrip_and_opencv(self, r):
        r = torch.tensor(r, dtype=DT)
        if r.norm() > math.pi - 1e-3:  # keep inside the principal range (away from the antipodal ambiguity)
            r = r / r.norm() * (math.pi - 1e-3) * 0.99
        R = fmgeo.axis_angle_to_matrix(r)
        back = fmgeo.matrix_to_axis_angle(R)
        ref = cv2.Rodrigues(R.numpy())[0][:, 0]
        assert (back - r).abs().max() < 1e-9, f"round trip error {(back - r).abs().max()} for r = {r.tolist()}"
        if r.norm() > 1e-4:  # cv2.Rodrigues rounds rotations below ~1e-5 rad to zero
            assert np.abs(back.numpy() - ref).max() < 1e-9, "differs from cv2.Rodrigues"

    def test_identity_and_pi(self):
        assert fmgeo.matrix_to_axis_angle(torch.eye(3, dtype=DT)).abs().max() == 0
        R = fmgeo.axis_angle_to_matrix(torch.tensor([0.0, math.pi, 0.0], dtype=DT))
        r = fmgeo.matrix_to_axis_angle(R)
        assert abs(r.norm().item() - math.pi) < 1e-9, f"angle {r.norm().item()} instead of pi"

    @pytest.mark.parametrize("scale", [0.0, 1e-5, 0.7, 2.5])
    def test_gradcheck(self, scale):
        r0 = torch.tensor([[0.2, 0.9, -0.4]], dtype=DT) * scale
        R = fmgeo.axis_angle_to_matrix(r0).requires_grad_()
        # Gradient of the composition with the tangent-space exponential map must be finite and match numerics.
        assert torch.autograd.gradcheck(fmgeo.matrix_to_axis_angle, (R,))

    def test_batched(self):
        R = _rand_R(6).reshape(2, 3, 3, 3)
        assert fmgeo.matrix_to_axis_angle(R).shape == (2, 3, 3)


class TestQuaternions:
    @pytest.mark.parametrize("B", [1, 5])
    def test_matches_kornia_wxyz(self, B):
        R = _rand_R(B, seed=B)
        q = fmgeo.matrix_to_quaternion(R)
        Rk = kornia.geometry.conversions.quaternion_to_rotation_matrix(q)
        assert (Rk - R).abs().max() < 1e-12, "fmgeo's quaternion order is not kornia's wxyz"
        assert (q[..., 0] >= 0).all(), "w must be >= 0"

    @SETTINGS
    @given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: sum(v * v for v in q) > 1e-2))
    def test_roundtrip(self, q):
        q = torch.tensor(q, dtype=DT)
        q = q / q.norm()
        q = q if q[0] >= 0 else -q
        back = fmgeo.matrix_to_quaternion(fmgeo.quaternion_to_matrix(q))
        assert (back - q).abs().max() < 1e-9 or (q[0].abs() < 1e-9 and (back + q).abs().max() < 1e-9), \
            f"round trip {back.tolist()} != {q.tolist()}"

    def test_tum_xyzw_order(self):
        # A rotation of 90 deg about z: TUM writes qx qy qz qw = 0 0 s c.
        s = math.sin(math.pi / 4)
        tum = torch.tensor([0.0, 0.0, s, s], dtype=DT)
        R = fmgeo.quaternion_to_matrix(tum[[3, 0, 1, 2]])
        ref = fmgeo.axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=DT))
        assert (R - ref).abs().max() < 1e-12

    def test_zero_quaternion(self):
        with pytest.raises(ValueError, match="q"):
            fmgeo.quaternion_to_matrix(torch.zeros(4))

    def test_gradcheck(self):
        q = torch.tensor([[0.9, 0.1, -0.3, 0.2]], dtype=DT, requires_grad=True)
        assert torch.autograd.gradcheck(fmgeo.quaternion_to_matrix, (q,))
        R = fmgeo.quaternion_to_matrix(q.detach()).requires_grad_()
        assert torch.autograd.gradcheck(fmgeo.matrix_to_quaternion, (R,))


class TestPoseFromRt:
    @pytest.mark.parametrize("B", [1, 4])
    def test_roundtrip(self, B):
        R, t = _rand_R(B), torch.randn(B, 3, dtype=DT)
        T = fmgeo.pose_from_rt(R, t)
        assert T.shape == (B, 4, 4)
        assert torch.equal(T[:, 3], torch.tensor([0, 0, 0, 1.0], dtype=DT).expand(B, 4))
        R2, t2 = fmgeo.rt_from_pose(T)
        assert torch.equal(R2, R) and torch.equal(t2, t)

    def test_gradcheck(self):
        R, t = _rand_R(2).requires_grad_(), torch.randn(2, 3, dtype=DT, requires_grad=True)
        assert torch.autograd.gradcheck(fmgeo.pose_from_rt, (R, t))

    def test_bad_input(self):
        with pytest.raises(ValueError, match="R and t"):
            fmgeo.pose_from_rt(_rand_R(2), torch.zeros(3, 3, dtype=DT))
        with pytest.raises(ValueError, match="t"):
            fmgeo.pose_from_rt(_rand_R(2), torch.zeros(2, 4, dtype=DT))
        with pytest.raises(ValueError, match="T"):
            fmgeo.rt_from_pose(torch.zeros(3, 3))


class TestInvertPose:
    @pytest.mark.parametrize("shape", [(1,), (3,), (2, 2)])
    def test_inverse(self, shape):
        B = int(np.prod(shape))
        T = fmgeo.pose_from_rt(_rand_R(B), torch.randn(B, 3, dtype=DT)).reshape(shape + (4, 4))
        err = (fmgeo.invert_pose(T) @ T - torch.eye(4, dtype=DT)).abs().max().item()
        assert err < 1e-12, f"inv(T) T - I = {err}"


class TestRelativePose:
    @pytest.mark.parametrize("B", [1, 3])
    def test_maps_source_points_to_target(self, B):
        T_world_src = fmgeo.pose_from_rt(_rand_R(B, 1), torch.randn(B, 3, dtype=DT))
        T_world_tgt = fmgeo.pose_from_rt(_rand_R(B, 2), torch.randn(B, 3, dtype=DT))
        P = torch.cat([torch.randn(B, 3, 5, dtype=DT), torch.ones(B, 1, 5, dtype=DT)], 1)  # world points
        X_s = fmgeo.invert_pose(T_world_src) @ P
        X_t = fmgeo.invert_pose(T_world_tgt) @ P
        T_tgt_src = fmgeo.relative_pose(T_world_src, T_world_tgt)
        err = (T_tgt_src @ X_s - X_t).abs().max().item()
        assert err < 1e-12, f"T_tgt_src X_s differs from X_t by {err}"

    def test_batch_mismatch(self):
        T = fmgeo.pose_from_rt(_rand_R(3), torch.zeros(3, 3, dtype=DT))
        with pytest.raises(ValueError, match="T_world_src"):
            fmgeo.relative_pose(T, T[:2])


class TestRotationErrorDeg:
    @SETTINGS
    @given(st.floats(0.0, 179.0), st.integers(0, 1000))
    def test_known_angle(self, deg, seed):
        R_gt = _rand_R(1, seed)
        axis = torch.nn.functional.normalize(torch.randn(1, 3, generator=torch.Generator().manual_seed(seed),
                                                         dtype=DT), dim=-1)
        R_pred = R_gt @ fmgeo.axis_angle_to_matrix(axis * math.radians(deg))
        err = fmgeo.rotation_error_deg(R_pred, R_gt)
        assert err.shape == (1,) and abs(err.item() - deg) < 1e-7, f"{err.item()} deg instead of {deg}"

    def test_gradient_finite_at_zero(self):
        R = _rand_R(2).requires_grad_()
        fmgeo.rotation_error_deg(R, R.detach()).sum().backward()
        assert torch.isfinite(R.grad).all()

    def test_shape_mismatch(self):
        with pytest.raises(ValueError, match="R_pred"):
            fmgeo.rotation_error_deg(_rand_R(2), _rand_R(3))


class TestTranslationErrorDeg:
    def test_scale_free_known_angle(self):
        t_gt = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0]], dtype=DT)
        t_pred = torch.tensor([[3.0, 3.0, 0.0], [0.0, -1.0, 0.0]], dtype=DT)
        err = fmgeo.translation_error_deg(t_pred, t_gt)
        assert torch.allclose(err, torch.tensor([45.0, 90.0], dtype=DT)), f"got {err.tolist()}"

    def test_zero_vector_is_nan(self):
        err = fmgeo.translation_error_deg(torch.zeros(1, 3), torch.ones(1, 3))
        assert torch.isnan(err).all()

    def test_bad_input(self):
        with pytest.raises(ValueError, match="t_pred"):
            fmgeo.translation_error_deg(torch.zeros(2, 2), torch.zeros(2, 3))
