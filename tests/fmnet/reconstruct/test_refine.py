import numpy as np
import pycolmap
import pytest

from fmnet.io import read_image
from fmnet.reconstruct import TrackBuilder, bundle_adjust, triangulate_track


def _observe(K, X, c2w, rng):
    """Every point seen in every view with 0.3 px of noise: ``(keypoints per view, tracks)``."""
    kps = []
    for T in c2w:
        w2c = np.linalg.inv(T)
        p = (X @ w2c[:3, :3].T + w2c[:3, 3]) @ K.T
        kps.append(p[:, :2] / p[:, 2:] + rng.normal(0, 0.3, (len(X), 2)))
    return kps, [np.stack([np.arange(len(c2w)), np.full(len(c2w), j)], 1) for j in range(len(X))]


def _scene(n=5, m=300, seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (m, 3))
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = 0.3 * np.arange(n)
    return (K, X, c2w) + _observe(K, X, c2w, rng)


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


def _turning_scene(n=8, m=400, seed=0):
    """A camera turning about a point (4 deg a step) with 1 cm steps of translation, points 1-2.5 m away."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    c2w = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        c2w[i, :3, :3] = Rotation.from_euler("yx", [4.0 * i, 1.5 * np.sin(i)], degrees=True).as_matrix()
        c2w[i, :3, 3] = [0.01 * i, 0.004 * np.cos(2 * i), 0.003 * i]
    ang = rng.uniform(-0.45, 0.45 + np.radians(4.0 * n), m)
    r = rng.uniform(1.0, 2.5, m)
    X = np.stack([r * np.sin(ang), rng.uniform(-0.5, 0.5, m) * r, r * np.cos(ang)], 1)
    kps, depths, obs = [], [], [[] for _ in range(m)]
    for i, T in enumerate(c2w):
        w2c = np.linalg.inv(T)
        Xc = X @ w2c[:3, :3].T + w2c[:3, 3]
        p = Xc @ K.T
        uv = p[:, :2] / p[:, 2:] + rng.normal(0, 0.3, (m, 2))
        seen = (Xc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < 160) & (uv[:, 1] >= 0) & (uv[:, 1] < 120)
        idx = np.flatnonzero(seen)
        kps.append(uv[idx])
        depths.append(Xc[idx, 2] * (1.0 + rng.normal(0, 0.05, len(idx))))  # a depth map's 5% noise
        for k, j in enumerate(idx):
            obs[j].append((i, k))
    tracks = [np.array(o) for o in obs if len(o) >= 2]
    return K, c2w, kps, depths, tracks


def test_bundle_adjustment_from_depth_recovers_a_turning_camera():
    """Where the chained translations are noise (each pair's 1 cm at 1-2 m is barely observable), triangulating
    with them leaves the adjustment near them; points from the keyframes' depth put the cameras back."""
    from fmnet.reconstruct import points_from_depth, umeyama_alignment

    K, c2w, kps, depths, tracks = _turning_scene()
    rng = np.random.default_rng(3)
    chained = c2w.copy()
    for i in range(2, len(c2w)):  # right rotations, steps of the right length in random directions
        step = np.linalg.norm(c2w[i, :3, 3] - c2w[i - 1, :3, 3])
        d = rng.normal(size=3)
        chained[i, :3, 3] = chained[i - 1, :3, 3] + step * d / np.linalg.norm(d)
    names = [f"{i}.png" for i in range(len(c2w))]

    def ate(T):
        s, R, t = umeyama_alignment(T[:, :3, 3], c2w[:, :3, 3])
        return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] @ (s * R).T + t - c2w[:, :3, 3]) ** 2, 1))))

    c = c2w[:, :3, 3]
    extent = float(np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, 1))))  # the path's own spread (3 cm)
    plain = bundle_adjust(K, (160, 120), names, chained, kps, tracks)
    from_depth = bundle_adjust(K, (160, 120), names, chained, kps, tracks, keypoint_depths=depths)
    assert from_depth.ok and from_depth.mean_reprojection_error < 0.5
    assert ate(from_depth.cam2world) < 0.1 * extent
    assert ate(from_depth.cam2world) < 0.3 * ate(plain.cam2world)  # 1.1 mm against 14 mm (the chain's)
    # the first points are the depth's back-projections; a keyframe without depth gives none
    good, X = points_from_depth(K, c2w, kps, [None, *depths[1:]], tracks)
    assert len(good) == len([t for t in tracks if (t[:, 0] > 0).any()]) and X.shape == (len(good), 3)
    with pytest.raises(ValueError, match="depth arrays"):
        points_from_depth(K, c2w, kps, depths[:-1], tracks)


def test_track_builder_stops_at_the_first_keyframe_that_no_longer_overlaps(sequence):
    """Each keyframe is matched with the previous ones newest first; the first without a verified overlap ends the
    matching (the older ones are further away still), so a long window costs nothing once the view has moved on."""
    from baselines.classic import SiftConfig, sift_features

    paths, K, _, _ = sequence
    feats = []
    for p in (paths[0], paths[1]):
        img = (read_image(p) * 255 + 0.5).astype(np.uint8)
        feats.append((sift_features(img, SiftConfig(max_features=2000)), img))
    rng = np.random.default_rng(0)
    noise = rng.random(feats[0][0].descriptors.shape).astype(np.float32)  # another view: nothing in common
    tb = TrackBuilder(K, window=6)
    tb.add(feats[0][0].keypoints, feats[0][0].descriptors)
    tb.add(rng.uniform(0, 120, (len(noise), 2)), noise)
    tb.add(feats[1][0].keypoints, feats[1][0].descriptors)
    assert tb.pair_inliers[(1, 2)] == 0
    assert (0, 2) not in tb.pair_inliers  # not matched: keyframe 1 ended the overlap
    assert all(0 not in t[:, 0] or 2 not in t[:, 0] for t in tb.tracks())


def _orbit_scene(n=8, m=600, seed=3):
    """Cameras on an arc looking at a box of points (yaw -20..20 deg, pitch +-6 deg): rotations that fix a focal
    length, which a translating camera alone does not."""
    rng = np.random.default_rng(seed)
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    X = rng.uniform([-1.5, -1.2, -1.5], [1.5, 1.2, 1.5], (m, 3)) + [0, 0, 6.0]
    c2w = np.tile(np.eye(4), (n, 1, 1))
    for i, (yaw, pitch) in enumerate(zip(np.linspace(-20, 20, n), 6 * np.sin(np.arange(n)))):
        a, b = np.radians(yaw), np.radians(pitch)
        Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
        R = Ry @ Rx
        c2w[i, :3, :3] = R
        c2w[i, :3, 3] = np.array([0, 0, 6.0]) - 6.0 * R[:, 2]  # looking at the box's centre from 6 m
    return (K, X, c2w) + _observe(K, X, c2w, rng)


def test_bundle_adjustment_refines_intrinsics_that_are_off():
    """A camera whose focal length is given 6% short and principal point 4 px off: with refine_intrinsics the
    adjustment recovers both and fits better; with the camera held fixed it keeps the wrong one."""
    K, X, c2w, kps, tracks = _orbit_scene()
    K_off = K.copy()
    K_off[0, 0] *= 0.94
    K_off[1, 1] *= 0.94
    K_off[0, 2] += 4.0
    names = [f"{i}.png" for i in range(len(c2w))]
    fixed = bundle_adjust(K_off, (160, 120), names, c2w, kps, tracks)
    free = bundle_adjust(K_off, (160, 120), names, c2w, kps, tracks, refine_intrinsics=True)
    assert fixed.ok and free.ok
    np.testing.assert_array_equal(fixed.K, K_off)
    assert abs(free.K[0, 0] - K[0, 0]) < 0.25 * abs(K_off[0, 0] - K[0, 0]), free.K
    assert abs(free.K[0, 2] - K[0, 2]) < 0.5 * abs(K_off[0, 2] - K[0, 2]), free.K
    assert free.mean_reprojection_error < fixed.mean_reprojection_error
    # the model's camera is the refined one, and every kept point's error is finite
    fx, fy, cx, cy = free.reconstruction.camera(1).params
    assert (fx, cx - 0.5) == pytest.approx((free.K[0, 0], free.K[0, 2]))
    assert all(np.isfinite(free.reconstruction.point3D(p).error) for p in free.reconstruction.point3D_ids())
    assert free.intrinsics_rejected is None and fixed.intrinsics_rejected is None


def test_refined_intrinsics_that_move_too_far_are_refused():
    """A camera translating sideways without turning does not fix its focal length: the refined one is refused
    unless the limit allows it, and the poses then come from the given camera."""
    K, X, c2w, kps, tracks = _scene(n=5, m=300, seed=2)
    names = [f"{i}.png" for i in range(5)]
    free = bundle_adjust(K, (160, 120), names, c2w, kps, tracks, refine_intrinsics=True, max_intrinsics_change=1e-6)
    fixed = bundle_adjust(K, (160, 120), names, c2w, kps, tracks)
    assert free.ok and free.intrinsics_rejected is not None and "more than" in free.intrinsics_rejected
    np.testing.assert_array_equal(free.K, K)
    np.testing.assert_allclose(free.cam2world, fixed.cam2world, atol=1e-9)


def test_refine_intrinsics_needs_the_adjustment():
    from fmnet.reconstruct import ReconstructOptions

    with pytest.raises(ValueError, match="needs the bundle adjustment"):
        ReconstructOptions(refine=False, refine_intrinsics=True)
