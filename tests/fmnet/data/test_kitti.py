"""KITTI odometry loader: the benchmark layout written here, errors, and the shared real stretch (epipolar check)."""

import cv2
import numpy as np
import pytest
import torch

import fmgeo
from fmnet.data import KITTIOdometryDataset, check_sample, make_dataset, read_kitti_calib, read_kitti_poses

FX, CX, CY, BASE = 700.0, 60.0, 20.0, 0.5


def _write_sequence(seq, frames=4, camera="image_0", labelled=True, poses_beside=True):
    (seq / camera).mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(frames):
        img = (rng.random((40, 120)) * 255).astype(np.uint8)
        cv2.imwrite(str(seq / camera / f"{i:06d}.png"), img)
    P0 = np.array([[FX, 0, CX, 0], [0, FX, CY, 0], [0, 0, 1, 0]])
    P1 = P0.copy()
    P1[0, 3] = -FX * BASE
    rows = [P0, P1, P0, P1]
    lines = [(f"P{i}: " if labelled else "") + " ".join(f"{v:.6e}" for v in P.ravel()) for i, P in enumerate(rows)]
    if labelled:
        lines.append("Tr: " + " ".join(["1"] * 12))
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    poses = np.tile(np.eye(4)[:3], (frames, 1, 1))
    poses[:, 2, 3] = np.arange(frames) * 1.0  # driving forward 1 m per frame
    text = "\n".join(" ".join(f"{v:.6e}" for v in T.ravel()) for T in poses) + "\n"
    if poses_beside:
        (seq.parent.parent / "poses").mkdir(exist_ok=True)
        (seq.parent.parent / "poses" / f"{seq.name}.txt").write_text(text)
    else:
        (seq / "poses.txt").write_text(text)


def test_benchmark_layout(tmp_path):
    seq = tmp_path / "sequences" / "00"
    _write_sequence(seq)
    ds = make_dataset("kitti", tmp_path / "sequences", size=None, gap=1)
    assert isinstance(ds, KITTIOdometryDataset) and len(ds) == 3
    s = ds[0]
    check_sample(s)
    assert s["has_pose"] and not s["has_depth"] and not s["has_flow"]
    np.testing.assert_allclose(s["K"].numpy(), [[FX, 0, CX], [0, FX, CY], [0, 0, 1]], atol=1e-4)
    # camera 0 moves forward 1 m: a source point at z = 5 is at z = 4 in the target
    np.testing.assert_allclose(s["T_tgt_src"][0, :3, 3].numpy(), [0, 0, -1.0], atol=1e-6)
    assert s["source"].shape == (3, 40, 120)


def test_single_folder_layout_and_right_camera(tmp_path):
    seq = tmp_path / "stretch"
    _write_sequence(seq, camera="image_1", labelled=False, poses_beside=False)
    ds = KITTIOdometryDataset(seq, size=None, gap=2)
    assert len(ds) == 2
    s = ds[0]
    np.testing.assert_allclose(s["T_tgt_src"][0, :3, 3].numpy(), [0, 0, -2.0], atol=1e-6)
    # the right camera's poses are camera 0's shifted by the baseline (identical relative motion here)
    np.testing.assert_allclose(ds.sequences["stretch"][0].cam2world[0, 3], BASE, atol=1e-9)


def test_calib_and_poses_readers(tmp_path):
    seq = tmp_path / "s"
    _write_sequence(seq, poses_beside=False)
    P = read_kitti_calib(seq / "calib.txt")
    assert sorted(P) == [0, 1, 2, 3] and P[1][0, 3] == pytest.approx(-FX * BASE)
    T = read_kitti_poses(seq / "poses.txt")
    assert T.shape == (4, 4, 4) and np.allclose(T[:, 3], [0, 0, 0, 1])


def test_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        KITTIOdometryDataset(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="no KITTI odometry sequence"):
        KITTIOdometryDataset(tmp_path)
    seq = tmp_path / "a"
    _write_sequence(seq, poses_beside=False)
    with pytest.raises(FileNotFoundError, match="camera 2"):
        KITTIOdometryDataset(seq, camera=2)
    with pytest.raises(ValueError, match="camera must be"):
        KITTIOdometryDataset(seq, camera=5)
    (seq / "image_0" / "000003.png").unlink()
    with pytest.raises(ValueError, match="3 images .* but 4 poses"):
        KITTIOdometryDataset(seq)
    (seq / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(ValueError, match="12 finite numbers"):
        read_kitti_calib(seq / "calib.txt")
    (seq / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="12 finite numbers per line"):
        read_kitti_poses(seq / "poses.txt")


def test_real_stretch_is_epipolar_consistent(real_data):
    """SIFT matches of a real pair fit the loaded relative pose (median Sampson error), the inverted pose does not."""
    path = real_data / "kitti_odometry_stretch"
    if not path.is_dir():
        pytest.skip(f"{path} absent")
    ds = make_dataset("kitti", path, size=None, gap=2, stride=20)
    assert len(ds) >= 2
    s = ds[1]
    check_sample(s)
    a, b = ((img.permute(1, 2, 0).numpy() * 255).astype(np.uint8)[:, :, 0] for img in (s["source"], s["targets"][0]))
    sift = cv2.SIFT_create(2000)
    (ka, da), (kb, db) = sift.detectAndCompute(a, None), sift.detectAndCompute(b, None)
    matches = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.7 * n.distance]
    assert len(matches) > 100
    x1 = torch.tensor([ka[m.queryIdx].pt for m in matches], dtype=torch.float64)[None]
    x2 = torch.tensor([kb[m.trainIdx].pt for m in matches], dtype=torch.float64)[None]
    K = s["K"].double()[None]
    T = s["T_tgt_src"][0].double()[None]

    def median_sampson(T):
        F = fmgeo.fundamental_from_pose(K, K, T[:, :3, :3], T[:, :3, 3])
        return float(fmgeo.sampson_distance(x1, x2, F).sqrt().median())

    good, inverted = median_sampson(T), median_sampson(torch.linalg.inv(T))
    assert good < 1.0, good
    assert inverted > 5 * good, (good, inverted)
