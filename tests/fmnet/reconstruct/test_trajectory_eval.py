import numpy as np
import pytest

from fmnet.reconstruct import (associate_timestamps, evaluate_trajectory, frame_timestamp, read_ground_truth,
                               trajectory_errors, umeyama_alignment, write_trajectory)


def _rot(axis, deg):
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def _trajectory(n=12, seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = _rot([0.1, 1, 0.2], 4 * i)
        T[i, :3, 3] = [0.3 * i, 0.05 * i ** 1.5, np.sin(i / 3)] + rng.normal(0, 0.01, 3)
    return T


def _similar(T, s, R, t):
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    return out


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(20, 3))
    R, t, s = _rot([1, 2, 3], 40), np.array([1.0, -2.0, 0.5]), 2.7
    s2, R2, t2 = umeyama_alignment(X, s * X @ R.T + t)
    assert s2 == pytest.approx(s)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    s3, _, _ = umeyama_alignment(X, X @ R.T + t, with_scale=False)
    assert s3 == 1.0


def test_umeyama_rejects_bad_input():
    with pytest.raises(ValueError, match="coincide"):
        umeyama_alignment(np.ones((5, 3)), np.random.default_rng(0).normal(size=(5, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        umeyama_alignment(np.ones((5, 2)), np.ones((5, 2)))


def test_ate_is_zero_for_a_similar_copy_and_the_offset_otherwise():
    gt = _trajectory()
    est = _similar(gt, 0.3, _rot([0, 0, 1], 70), np.array([5.0, 1.0, 0.0]))
    e = trajectory_errors(est, gt)
    assert e.ate_rmse < 1e-9 and e.rpe_trans_rmse < 1e-9 and e.rpe_rot_deg < 1e-5
    assert e.scale == pytest.approx(1 / 0.3)
    # one pose moved by d: the aligned error is at most d and the RMSE is positive
    bad = gt.copy()
    bad[5, :3, 3] += [0.2, 0.0, 0.0]
    e2 = trajectory_errors(bad, gt, align="none")
    assert e2.ate_rmse == pytest.approx(0.2 / np.sqrt(len(gt)))
    assert e2.ate_max == pytest.approx(0.2)
    # a rotation error of one relative step shows in the RPE rotation
    rot = gt.copy()
    rot[6:, :3, :3] = rot[6:, :3, :3] @ _rot([0.1, 1, 0.2], 3)  # about the path's own axis: commutes
    assert trajectory_errors(rot, gt).rpe_rot_deg == pytest.approx(3 / (len(gt) - 1), rel=1e-6)


def test_trajectory_errors_checks_shapes():
    gt = _trajectory()
    with pytest.raises(ValueError, match="estimated poses but"):
        trajectory_errors(gt[:5], gt)
    with pytest.raises(ValueError, match="align"):
        trajectory_errors(gt, gt, align="sim2")


def test_associate_timestamps_nearest_within_max_dt():
    ei, gi = associate_timestamps(np.array([0.0, 1.01, 2.5, 3.0]), np.array([3.0, 1.0, 0.0]), 0.02)
    assert ei.tolist() == [0, 1, 3] and gi.tolist() == [2, 1, 0]


def test_frame_timestamp():
    assert frame_timestamp("1305031242.693671.png", 3) == pytest.approx(1305031242.693671)
    assert frame_timestamp("000012.png", 3) == 12
    assert frame_timestamp("frame-000120.color.jpg", 3) == 120
    assert frame_timestamp("left.png", 3) == 3


def test_evaluate_trajectory_files_round_trip(tmp_path):
    gt = _trajectory()
    stamps = np.arange(len(gt)) * 10.0
    write_trajectory(tmp_path / "gt.txt", stamps, gt, [f"f{i}" for i in range(len(gt))])
    est = _similar(gt[::2], 2.0, _rot([1, 0, 0], 20), np.zeros(3))
    write_trajectory(tmp_path / "est.txt", stamps[::2], est, [f"f{i}" for i in range(0, len(gt), 2)])
    e = evaluate_trajectory(tmp_path / "est.txt", tmp_path / "gt.txt")
    assert e.num_poses == 6 and e.num_ground_truth == 12 and e.ate_rmse < 1e-6
    with pytest.raises(ValueError, match="within max_dt"):
        evaluate_trajectory((stamps + 5.0, gt), tmp_path / "gt.txt")


def test_read_ground_truth_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_ground_truth(tmp_path / "missing.txt")
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="neither a TUM"):
        read_ground_truth(tmp_path / "bad.txt")
    with pytest.raises(FileNotFoundError, match="no ground truth"):
        read_ground_truth(tmp_path)


def test_read_ground_truth_of_the_shared_sequences(real_data):
    ts, T = read_ground_truth(real_data / "7scenes_redkitchen")
    assert len(ts) == 100 and ts[1] == 10 and T.shape == (100, 4, 4)
    ts, T = read_ground_truth(real_data / "kitti_odometry_stretch")
    assert len(ts) == 51 and ts[:3].tolist() == [0, 1, 2]
