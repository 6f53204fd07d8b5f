import numpy as np
import pytest

from fmnet.reconstruct import ChainedTrajectory, scale_from_overlap, scale_from_points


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
