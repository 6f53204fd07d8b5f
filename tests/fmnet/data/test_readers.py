import cv2
import numpy as np
import pytest

from fmnet.data import check_pose_matrix, decode_rgb, read_depth_png, read_matrix, read_rgb


class TestReadRgb:
    def test_rgb_order(self, tmp_path):
        img = np.zeros((4, 5, 3), np.uint8)
        img[..., 2] = 255  # BGR red
        cv2.imwrite(str(tmp_path / "a.png"), img)
        rgb = read_rgb(tmp_path / "a.png")
        assert rgb.shape == (4, 5, 3) and rgb.dtype == np.float32 and rgb[0, 0, 0] == 1 and rgb[0, 0, 2] == 0
        ok, buf = cv2.imencode(".png", img)
        assert np.array_equal(decode_rgb(buf), rgb)

    def test_bad(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="image not found"):
            read_rgb(tmp_path / "none.png")
        (tmp_path / "bad.png").write_bytes(b"xx")
        with pytest.raises(ValueError, match="not a readable image"):
            read_rgb(tmp_path / "bad.png")
        with pytest.raises(ValueError, match="cannot decode"):
            decode_rgb(b"abc")


class TestReadDepthPng:
    def test_scale_and_invalid(self, tmp_path):
        raw = np.array([[0, 1000], [65535, 2500]], np.uint16)
        cv2.imwrite(str(tmp_path / "d.png"), raw)
        d = read_depth_png(tmp_path / "d.png", 1000.0)
        np.testing.assert_allclose(d, [[0, 1], [0, 2.5]])

    def test_bad(self, tmp_path):
        cv2.imwrite(str(tmp_path / "d8.png"), np.zeros((2, 2), np.uint8))
        with pytest.raises(ValueError, match="16-bit"):
            read_depth_png(tmp_path / "d8.png", 1000.0)
        with pytest.raises(FileNotFoundError, match="depth image not found"):
            read_depth_png(tmp_path / "x.png", 1000.0)


class TestReadMatrix:
    def test_shapes(self, tmp_path):
        np.savetxt(tmp_path / "m.txt", np.arange(16).reshape(4, 4))
        assert read_matrix(tmp_path / "m.txt", (4, 4))[3, 3] == 15
        (tmp_path / "flat.txt").write_text(" ".join(map(str, range(9))))
        assert read_matrix(tmp_path / "flat.txt", (3, 3))[2, 2] == 8
        with pytest.raises(ValueError, match="expected a 3x3"):
            read_matrix(tmp_path / "m.txt", (3, 3))
        (tmp_path / "junk.txt").write_text("a b c")
        with pytest.raises(ValueError, match="cannot parse"):
            read_matrix(tmp_path / "junk.txt", (3, 3))


class TestCheckPoseMatrix:
    def test_snaps_to_rotation(self):
        T = np.eye(4)
        T[:3, :3] += 1e-3 * np.random.default_rng(0).normal(size=(3, 3))
        out = check_pose_matrix(T, "p")
        R = out[:3, :3]
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and abs(np.linalg.det(R) - 1) < 1e-12

    def test_bad(self):
        with pytest.raises(ValueError, match="non-finite"):
            check_pose_matrix(np.full((4, 4), np.inf), "p")
        T = np.eye(4)
        T[3, 3] = 2
        with pytest.raises(ValueError, match="last pose row"):
            check_pose_matrix(T, "p")
