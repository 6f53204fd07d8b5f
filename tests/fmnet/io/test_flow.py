"""Tests of fmnet.io.flow: .flo round trips and the colour wheel."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from fmnet.io import color_from_flow, read_flo, write_flo, write_flow_png


class TestWriteFlo:
    @pytest.mark.parametrize("layout", ["hw2", "2hw_tensor"])
    def test_roundtrip_exact(self, tmp_path, layout):
        f = np.random.default_rng(0).standard_normal((9, 11, 2)).astype(np.float32) * 10
        arg = f if layout == "hw2" else torch.from_numpy(f).permute(2, 0, 1)
        out = read_flo(write_flo(tmp_path / "a.flo", arg))
        assert out.shape == (9, 11, 2) and np.array_equal(out, f)

    def test_header_and_nonfinite(self, tmp_path):
        f = np.zeros((3, 4, 2), np.float32)
        f[0, 0, 0] = np.inf
        raw = write_flo(tmp_path / "a.flo", f).read_bytes()
        assert np.frombuffer(raw[:4], "<f4")[0] == np.float32(202021.25)
        assert tuple(np.frombuffer(raw[4:12], "<i4")) == (4, 3) and len(raw) == 12 + 3 * 4 * 2 * 4
        assert read_flo(tmp_path / "a.flo")[0, 0, 0] == 0

    def test_bad_shape(self, tmp_path):
        with pytest.raises(ValueError, match="flow must be"):
            write_flo(tmp_path / "a.flo", np.zeros((3, 4, 3)))


class TestReadFlo:
    def test_bad_magic_and_truncated(self, tmp_path):
        (tmp_path / "a.flo").write_bytes(b"PIEH" + b"\0" * 20)
        with pytest.raises(ValueError, match="magic"):
            read_flo(tmp_path / "a.flo")
        raw = np.array([202021.25], "<f4").tobytes() + np.array([4, 3], "<i4").tobytes() + b"\0" * 8
        (tmp_path / "t.flo").write_bytes(raw)
        with pytest.raises(ValueError, match="header says 4x3x2"):
            read_flo(tmp_path / "t.flo")
        with pytest.raises(FileNotFoundError):
            read_flo(tmp_path / "none.flo")


class TestColorFromFlow:
    def test_zero_is_white_and_shape(self):
        c = color_from_flow(np.zeros((4, 5, 2), np.float32))
        assert c.shape == (4, 5, 3) and c.dtype == np.uint8 and (c == 255).all()

    def test_directions_differ_and_saturate(self):
        f = np.zeros((1, 4, 2), np.float32)
        f[0, 0] = (1, 0)
        f[0, 1] = (-1, 0)
        f[0, 2] = (0, 1)
        f[0, 3] = (0, -1)
        c = color_from_flow(f).astype(int)
        assert len({tuple(x) for x in c[0]}) == 4, f"directions share a colour: {c[0].tolist()}"
        assert (c.min(axis=2) < 60).all(), f"unit flow at max magnitude not saturated: {c[0].tolist()}"

    def test_nonfinite_black(self):
        f = np.zeros((1, 2, 2), np.float32)
        f[0, 0, 1] = np.nan
        assert (color_from_flow(f)[0, 0] == 0).all()


class TestWriteFlowPng:
    def test_readable(self, tmp_path):
        p = write_flow_png(tmp_path / "f.png", torch.randn(2, 6, 7))
        assert cv2.imread(str(p)).shape == (6, 7, 3)
