"""Tests of fmnet.io.pointcloud: back-projection of valid pixels and binary PLY files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fmnet.io import points_from_depth, read_ply, write_ply

K = np.array([[50.0, 0.0, 7.5], [0.0, 40.0, 5.0], [0.0, 0.0, 1.0]])


class TestPointsFromDepth:
    @pytest.mark.parametrize("as_tensor", [False, True])
    def test_valid_pixels_only_and_reprojection(self, as_tensor):
        rng = np.random.default_rng(0)
        d = rng.uniform(1, 5, (11, 16)).astype(np.float32)
        d[0, :3] = 0.0
        d[4, 4] = np.nan
        img = rng.integers(0, 256, (11, 16, 3), dtype=np.uint8)
        arg_d = torch.from_numpy(d)[None] if as_tensor else d
        pts, cols = points_from_depth(arg_d, K, img)
        valid = np.isfinite(d) & (d > 0)
        assert pts.shape == (valid.sum(), 3) and cols.shape == pts.shape and cols.dtype == np.uint8
        assert np.array_equal(cols, img[valid])
        v, u = np.nonzero(valid)
        proj = pts @ K.T
        err = np.abs(proj[:, :2] / proj[:, 2:] - np.stack([u, v], 1)).max()
        assert err < 1e-4, f"points do not reproject onto their pixels (off by {err} px)"
        assert np.allclose(pts[:, 2], d[valid], rtol=1e-6)

    def test_float_image_and_default_colour(self):
        d = np.ones((3, 4), np.float32)
        _, cols = points_from_depth(d, K, torch.full((3, 3, 4), 1.0))
        assert (cols == 255).all()
        _, grey = points_from_depth(d, K)
        assert grey.shape == (12, 3)

    def test_bad(self):
        with pytest.raises(ValueError, match="depth must be"):
            points_from_depth(np.ones((2, 3, 4)), K)
        with pytest.raises(ValueError, match="image must be"):
            points_from_depth(np.ones((3, 4)), K, np.zeros((4, 3, 3), np.uint8))


class TestWritePly:
    def test_header_count_and_roundtrip(self, tmp_path):
        rng = np.random.default_rng(1)
        pts = rng.normal(size=(57, 3)).astype(np.float32)
        cols = rng.integers(0, 256, (57, 3), dtype=np.uint8)
        p = write_ply(tmp_path / "c.ply", pts, cols)
        raw = p.read_bytes()
        header = raw[:raw.index(b"end_header\n")].decode().splitlines()
        assert header[:2] == ["ply", "format binary_little_endian 1.0"] and "element vertex 57" in header
        assert len(raw) - raw.index(b"end_header\n") - len(b"end_header\n") == 57 * 15
        got_p, got_c = read_ply(p)
        assert np.array_equal(got_p, pts) and np.array_equal(got_c, cols)

    def test_empty_cloud(self, tmp_path):
        p = write_ply(tmp_path / "e.ply", np.zeros((0, 3)))
        assert read_ply(p)[0].shape == (0, 3)

    def test_bad(self, tmp_path):
        with pytest.raises(ValueError, match="points must be"):
            write_ply(tmp_path / "x.ply", np.zeros((5, 2)))
        with pytest.raises(ValueError, match="non-finite"):
            write_ply(tmp_path / "x.ply", np.full((1, 3), np.inf))
        with pytest.raises(ValueError, match="colors must be"):
            write_ply(tmp_path / "x.ply", np.zeros((5, 3)), np.zeros((4, 3)))


class TestReadPly:
    def test_rejects_other_plys(self, tmp_path):
        (tmp_path / "a.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
        with pytest.raises(ValueError, match="little-endian"):
            read_ply(tmp_path / "a.ply")
        write_ply(tmp_path / "t.ply", np.zeros((3, 3)))
        (tmp_path / "t.ply").write_bytes((tmp_path / "t.ply").read_bytes()[:-4])
        with pytest.raises(ValueError, match="data bytes"):
            read_ply(tmp_path / "t.ply")
        with pytest.raises(FileNotFoundError):
            read_ply(tmp_path / "none.ply")
