import numpy as np
import pytest

from fmnet.reconstruct import ChainedTrajectory, scale_from_overlap, scale_from_points, two_view_depths


def test_scale_from_overlap_recovers_the_scale(sequence):
    _, K, c2w, depths = sequence
    T_1_0 = np.linalg.inv(c2w[1]) @ c2w[0]
    scale, n = scale_from_overlap(depths[0], K, T_1_0, depths[1] / 2.5)
    assert n > 500
    assert scale == pytest.approx(2.5, rel=0.02)


def test_scale_from_overlap_needs_an_overlap(sequence):
    _, K, c2w, depths = sequence
    T_away = np.eye(4)
    T_away[0, 3] = 100.0  # the previous keyframe's points leave the image
    scale, n = scale_from_overlap(depths[0], K, T_away, depths[1])
    assert scale is None and n < 200
    with pytest.raises(ValueError, match="one size"):
        scale_from_overlap(depths[0], K, T_away, depths[1][:-1])


def test_scale_from_points():
    s, n = scale_from_points(np.array([2.0, 4.0, 6.0, 0.0]), np.array([1.0, 2.0, 3.0, 1.0]), min_points=3)
    assert s == pytest.approx(2.0) and n == 3
    assert scale_from_points(np.ones(3), np.ones(3), min_points=5)[0] is None


def test_two_view_depths_of_the_rendered_pixels(sequence):
    # pixels of frame 0 and where the true depth puts them in frame 2: triangulated with the pair's pose at unit
    # length, the depths are the true ones divided by the baseline, in both cameras; a pair of pixels that does
    # not match (off by 5 px), a point behind and a ray pair at a tiny angle are not kept
    _, K, c2w, depths = sequence
    T = np.linalg.inv(c2w[2]) @ c2w[0]
    base = float(np.linalg.norm(T[:3, 3]))
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(20, 140, 60), rng.uniform(15, 105, 60)], 1).round()
    z = depths[0][uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64)
    X = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T * z[:, None]
    Xb = X @ T[:3, :3].T + T[:3, 3]
    pb = Xb @ K.T
    uv_b = pb[:, :2] / pb[:, 2:]
    T_unit = T.copy()
    T_unit[:3, 3] /= base
    uv_b[0, 1] += 5.0
    za, zb, ok = two_view_depths(uv, uv_b, K, T_unit)
    assert not ok[0] and ok[1:].all()
    np.testing.assert_allclose(za[1:], z[1:] / base, rtol=1e-6)
    np.testing.assert_allclose(zb[1:], Xb[1:, 2] / base, rtol=1e-6)
    far = np.array([[80.0, 60.0]])
    T_small = np.eye(4)
    T_small[0, 3] = 1e-3  # rays 1 unit away meet at 0.06 deg
    assert not two_view_depths(far, far - [0.144 * 1e-3, 0.0], K, T_small, min_angle_deg=1.0)[2][0]
    T_fwd = np.eye(4)
    T_fwd[0, 3] = -1.0
    assert not two_view_depths(far, far + [20.0, 0.0], K, T_fwd)[2][0]  # the rays meet behind the cameras
    with pytest.raises(ValueError, match="pixels"):
        two_view_depths(uv, uv_b[:-1], K, T_unit)


def test_chained_trajectory_composes_scaled_pairs(sequence):
    _, _, c2w, _ = sequence
    chain = ChainedTrajectory()
    world0 = np.linalg.inv(c2w[0])
    for i in range(1, len(c2w)):
        T = np.linalg.inv(c2w[i]) @ c2w[i - 1]
        n = np.linalg.norm(T[:3, 3])
        T[:3, 3] /= n  # the pair's own unit
        chain.add_pair(T, n, "truth")
    np.testing.assert_allclose(chain.as_array(), world0 @ c2w, atol=1e-9)
    with pytest.raises(ValueError, match="positive scale"):
        chain.add_pair(np.eye(4), 0.0, "bad")
