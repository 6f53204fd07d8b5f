"""Tests of fmnet.io.depth: .npy, PFM and 16-bit PNG round trips and their scale metadata."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from fmnet.io import (depth_png16_divisor, read_depth_png16, read_pfm, write_depth_npy, write_depth_png16,
                      write_pfm)


def _depth(h=10, w=13, seed=0, top=20.0):
    d = np.random.default_rng(seed).uniform(0.5, top, (h, w)).astype(np.float32)
    d[0, 0] = 0.0
    return d


class TestWriteDepthNpy:
    @pytest.mark.parametrize("shape", [(10, 13), (1, 10, 13), (1, 1, 10, 13)])
    def test_roundtrip_and_invalid_to_zero(self, tmp_path, shape):
        d = _depth()
        d[1, 1], d[2, 2] = np.nan, -3.0
        p = write_depth_npy(tmp_path / "d.npy", torch.from_numpy(d).reshape(shape))
        out = np.load(p)
        assert out.dtype == np.float32 and out.shape == (10, 13)
        assert np.isfinite(out).all() and out[1, 1] == 0 and out[2, 2] == 0
        ok = np.isfinite(d) & (d > 0)
        assert np.array_equal(out[ok], d[ok])

    def test_bad_shape(self, tmp_path):
        with pytest.raises(ValueError, match="depth must be"):
            write_depth_npy(tmp_path / "d.npy", np.zeros((2, 3, 4)))


class TestWritePfm:
    @pytest.mark.parametrize("shape", [(10, 13), (7, 5, 3)])
    def test_roundtrip_exact(self, tmp_path, shape):
        arr = np.random.default_rng(2).standard_normal(shape).astype(np.float32)
        out = read_pfm(write_pfm(tmp_path / "a.pfm", arr))
        assert out.shape == shape and np.array_equal(out, arr), "PFM round trip not exact (row order?)"

    def test_header(self, tmp_path):
        write_pfm(tmp_path / "a.pfm", np.zeros((4, 6), np.float32))
        head = (tmp_path / "a.pfm").read_bytes()[:12]
        assert head.startswith(b"Pf\n6 4\n-1.0\n")

    def test_bad_shape(self, tmp_path):
        with pytest.raises(ValueError, match="image must be"):
            write_pfm(tmp_path / "a.pfm", np.zeros((2, 3, 4, 5)))


class TestReadPfm:
    def test_not_pfm_and_truncated(self, tmp_path):
        (tmp_path / "x.pfm").write_bytes(b"P6\n1 1\n255\n...")
        with pytest.raises(ValueError, match="not a PFM"):
            read_pfm(tmp_path / "x.pfm")
        (tmp_path / "t.pfm").write_bytes(b"Pf\n4 4\n-1.0\n" + b"\0" * 12)
        with pytest.raises(ValueError, match="header says 4x4"):
            read_pfm(tmp_path / "t.pfm")
        with pytest.raises(FileNotFoundError):
            read_pfm(tmp_path / "none.pfm")

    def test_big_endian(self, tmp_path):
        arr = np.arange(6, dtype=np.float32).reshape(2, 3)
        (tmp_path / "b.pfm").write_bytes(b"Pf\n3 2\n1.0\n" + arr[::-1].astype(">f4").tobytes())
        assert np.array_equal(read_pfm(tmp_path / "b.pfm"), arr)


class TestDepthPng16Divisor:
    @pytest.mark.parametrize("top,expect", [(6.0, 10000), (60.0, 1000), (0.5, 100000), (70000.0, 1)])
    def test_values(self, top, expect):
        d = np.array([[top, 0.1]], np.float32)
        assert depth_png16_divisor(d) == expect
        assert top * expect <= 65535 or expect == 1


class TestWriteDepthPng16:
    @pytest.mark.parametrize("top", [5.0, 300.0])
    def test_roundtrip_within_quantisation(self, tmp_path, top):
        d = _depth(top=top)
        p, div = write_depth_png16(tmp_path / "d.png", d, unit="metre")
        out, div2 = read_depth_png16(p)
        assert div == div2
        err = np.abs(out - d).max()
        assert err <= 0.5 / div + 1e-6 * top, f"16-bit depth off by {err} with divisor {div}"
        assert out[0, 0] == 0
        assert cv2.imread(str(p), cv2.IMREAD_UNCHANGED).dtype == np.uint16, "not a 16-bit PNG"
        with Image.open(p) as im:  # (Pillow before 10 reports a 16-bit PNG as mode "I", later as "I;16")
            assert im.text["depth_unit"] == "metre"
            assert im.text["depth_divisor"] == str(div)

    def test_clipped_with_warning(self, tmp_path, caplog):
        _, div = write_depth_png16(tmp_path / "d.png", np.array([[10.0, 1.0]], np.float32), divisor=10000)
        out, _ = read_depth_png16(tmp_path / "d.png")
        assert div == 10000 and np.isclose(out[0, 0], 6.5535) and "clipped" in caplog.text

    def test_bad_divisor(self, tmp_path):
        with pytest.raises(ValueError, match="divisor"):
            write_depth_png16(tmp_path / "d.png", _depth(), divisor=0)


class TestReadDepthPng16:
    def test_divisor_from_name(self, tmp_path):
        Image.fromarray(np.array([[5000, 0]], np.uint16)).save(tmp_path / "depth_div5000.png")
        out, div = read_depth_png16(tmp_path / "depth_div5000.png")
        assert div == 5000 and np.allclose(out, [[1.0, 0.0]])

    def test_no_divisor_or_8bit(self, tmp_path):
        Image.fromarray(np.array([[5000, 0]], np.uint16)).save(tmp_path / "d.png")
        with pytest.raises(ValueError, match="divisor"):
            read_depth_png16(tmp_path / "d.png")
        Image.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / "g_div10.png")
        with pytest.raises(ValueError, match="16-bit"):
            read_depth_png16(tmp_path / "g_div10.png")
