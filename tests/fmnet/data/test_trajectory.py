import math

import numpy as np
import pytest

from fmnet.data.trajectory import intrinsics_from_fov, look_at, small_rotation, target_pose


class TestLookAt:
    def test_axes(self):
        T = look_at(np.array([0.0, 0, 1]), np.array([5.0, 0, 1]))
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(R) - 1) < 1e-12
        np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)  # looks along +x
        np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # image down = world down

    def test_roll(self):
        T = look_at(np.zeros(3), np.array([0.0, 3, 0]), roll=math.pi / 2)
        np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)
        np.testing.assert_allclose(T[:3, 0], [0, 0, -1], atol=1e-12)

    def test_straight_down_is_finite(self):
        T = look_at(np.array([0.0, 0, 5]), np.zeros(3))
        assert np.isfinite(T).all()

    def test_bad(self):
        with pytest.raises(ValueError, match="coincide"):
            look_at(np.zeros(3), np.zeros(3))


class TestIntrinsicsFromFov:
    def test_fov(self):
        K = intrinsics_from_fov(320, 256, 90.0)
        assert abs(K[0, 0] - 160) < 1e-9 and K[0, 2] == 159.5 and K[1, 2] == 127.5


class TestTargetPose:
    @pytest.mark.parametrize("motion", ["forward", "sideways", "orbit", "roll", "random"])
    def test_rigid_and_moved(self, motion):
        rng = np.random.default_rng(0)
        src = look_at(np.array([0.0, 0, 1.5]), np.array([6.0, 0, 1]))
        T = target_pose(rng, src, np.array([6.0, 0, 1]), motion, 1.0, 20.0, 20.0, 3.0)
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        d = np.linalg.norm(T[:3, 3] - src[:3, 3])
        assert d > 0.3, f"{motion}: camera moved only {d:.3f} m"

    def test_bad_motion(self):
        with pytest.raises(ValueError, match="motion"):
            target_pose(np.random.default_rng(0), np.eye(4), np.array([0, 0, 5.0]), "jump", 1, 1, 1, 1)


class TestSmallRotation:
    def test_angle_bound(self):
        R = small_rotation(np.random.default_rng(1), 5.0)
        ang = math.degrees(math.acos((np.trace(R) - 1) / 2))
        assert ang <= 5.0 + 1e-9
