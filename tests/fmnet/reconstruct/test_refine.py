import numpy as np
import pycolmap
import pytest

from fmnet.io import read_image
from fmnet.reconstruct import TrackBuilder, bundle_adjust, triangulate_track


def _scene(n=5, m=300, seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (m, 3))
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = 0.3 * np.arange(n)
    kps = []
    for T in c2w:
        w2c = np.linalg.inv(T)
        p = (X @ w2c[:3, :3].T + w2c[:3, 3]) @ K.T
        kps.append(p[:, :2] / p[:, 2:] + rng.normal(0, 0.3, (m, 2)))
    tracks = [np.stack([np.arange(n), np.full(n, j)], 1) for j in range(m)]
    return K, X, c2w, kps, tracks


def test_triangulate_track_is_exact_without_noise():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    X = np.array([0.3, -0.2, 5.0])
    P = []
    for x in (0.0, 0.5, 1.0):
        Rt = np.hstack([np.eye(3), [[-x], [0], [0]]])
        P.append(K @ Rt)
    P = np.array(P)
    uv = np.array([(p @ np.append(X, 1))[:2] / (p @ np.append(X, 1))[2] for p in P])
    np.testing.assert_allclose(triangulate_track(P, uv), X, atol=1e-9)


def test_bundle_adjustment_corrects_perturbed_poses(tmp_path):
    K, X, c2w, kps, tracks = _scene()
    rng = np.random.default_rng(1)
    noisy = c2w.copy()
    noisy[2:, :3, 3] += rng.normal(0, 0.03, (3, 3))
    r = bundle_adjust(K, (160, 120), [f"{i}.png" for i in range(5)], noisy, kps, tracks)
    assert r.ok and r.mean_reprojection_error < r.initial_reprojection_error
    assert r.mean_reprojection_error < 0.5
    err_before = np.abs(noisy[:, :3, 3] - c2w[:, :3, 3]).max()
    assert np.abs(r.cam2world[:, :3, 3] - c2w[:, :3, 3]).max() < 0.4 * err_before
    # the model is a COLMAP reconstruction that pycolmap reads back
    r.reconstruction.write_binary(str(tmp_path))
    back = pycolmap.Reconstruction(str(tmp_path))
    assert back.num_reg_images() == 5 and back.num_points3D() == len(r.points)
    assert back.compute_mean_reprojection_error() == pytest.approx(r.mean_reprojection_error, rel=1e-6)


def test_bundle_adjustment_with_too_few_tracks_keeps_the_poses():
    K, X, c2w, kps, tracks = _scene(m=10)
    r = bundle_adjust(K, (160, 120), [f"{i}.png" for i in range(5)], c2w, kps, tracks)
    assert not r.ok
    np.testing.assert_array_equal(r.cam2world, c2w)


def test_track_builder_links_keyframes(sequence):
    from baselines.classic import SiftConfig, sift_features

    paths, K, c2w, _ = sequence
    tb = TrackBuilder(K, window=2)
    for p in paths[:4]:
        img = (read_image(p) * 255 + 0.5).astype(np.uint8)
        f = sift_features(img, SiftConfig(max_features=2000))
        tb.add(f.keypoints, f.descriptors, img)
    tracks = tb.tracks()
    assert len(tracks) > 50
    assert set(tb.pair_inliers) == {(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)}
    assert max(len(t) for t in tracks) >= 3
    # with the true poses the tracks triangulate within a pixel or two
    r = bundle_adjust(K, (160, 120), [p.name for p in paths[:4]], c2w[:4], tb.keypoints, tracks, tb.colors)
    assert r.ok and r.initial_reprojection_error < 2.0
