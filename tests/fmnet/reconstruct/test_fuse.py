import numpy as np
import pytest

from fmnet.reconstruct import FusionConfig, fuse_depth_maps


def test_fusion_keeps_consistent_points_and_drops_single_view_ones(sequence):
    _, K, c2w, depths = sequence
    noisy = depths.copy()
    noisy[2, 40:60, 60:90] *= 0.6  # a floating patch that only view 2 sees

    def load(i):
        return noisy[i], None

    pts, cols, stats = fuse_depth_maps(load, K, c2w, FusionConfig(neighbours=2, min_consistent=1, rel_tol=0.02))
    assert len(pts) > 0.5 * sum(stats["candidates"]) and cols.shape == pts.shape
    # every kept point lies on the true surface of some view: its depth in view 0's frame matches view 0's depth
    # where it projects there (checked for the points that view 0 sees)
    w2c = np.linalg.inv(c2w[0])
    X = pts @ w2c[:3, :3].T + w2c[:3, 3]
    uv = X @ K.T
    u, v = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
    inside = (u >= 0) & (u < 160) & (v >= 0) & (v < 120)
    d = depths[0][v[inside], u[inside]]
    rel = np.abs(X[inside, 2] - d) / d
    assert np.median(rel) < 0.01
    # the patch's points are gone: view 2's pixels in it are not kept
    patch = FusionConfig(neighbours=2, min_consistent=1, rel_tol=0.02, stride=1)
    only2 = lambda i: (noisy[i] if i == 2 else depths[i], None)  # noqa: E731
    pts_all, _, s_all = fuse_depth_maps(only2, K, c2w, patch)
    kept2 = s_all["kept"][2] / s_all["candidates"][2]
    assert kept2 < 1.0 - 0.9 * (20 * 30) / (depths[2] > 0).sum()


def test_fusion_needs_a_second_view():
    with pytest.raises(ValueError, match="exceeds"):
        FusionConfig(neighbours=1, min_consistent=3)
    with pytest.raises(ValueError, match="cam2world"):
        fuse_depth_maps(lambda i: (np.ones((4, 4)), None), np.eye(3), np.eye(4))
