"""Tests of fmnet.io.visualize: inverse-depth colours and the summary row."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from fmnet.io import color_from_inverse_depth, inverse_depth_range, summary_image, write_summary


class TestInverseDepthRange:
    def test_percentiles_of_valid(self):
        d = np.linspace(1, 10, 100).reshape(10, 10)
        d[0, 0] = 0
        lo, hi = inverse_depth_range(d, 0, 100)
        assert np.isclose(lo, 0.1) and np.isclose(hi, 1 / d[0, 1])

    def test_no_valid(self):
        assert inverse_depth_range(np.zeros((3, 3))) == (0.0, 1.0)


class TestColorFromInverseDepth:
    def test_near_brighter_and_invalid_black(self):
        d = np.tile(np.linspace(1, 10, 16), (4, 1))
        d[0, 0] = 0
        c = color_from_inverse_depth(d)
        assert c.shape == (4, 16, 3) and c.dtype == np.uint8
        assert (c[0, 0] == 0).all()
        lum = c[1].astype(int).sum(axis=1)
        assert lum[1] > lum[-1], f"near pixel ({lum[1]}) not brighter than far ({lum[-1]}) (magma)"

    def test_bad(self):
        with pytest.raises(ValueError, match="depth must be"):
            color_from_inverse_depth(np.ones((2, 3, 4)))


class TestSummaryImage:
    @pytest.mark.parametrize("n,gt", [(1, False), (3, True)])
    def test_panels(self, n, gt):
        H, W = 32, 40
        src = torch.rand(3, H, W)
        flows = [torch.randn(2, H, W) for _ in range(n)]
        d = np.random.default_rng(0).uniform(1, 3, (H, W))
        img = summary_image(src, flows, d, depth_gt=d * 2 if gt else None)
        panels = 1 + n + (2 if gt else 1)
        assert img.dtype == np.uint8 and img.shape[1] == W * panels and img.shape[0] > H

    def test_size_mismatch(self):
        with pytest.raises(ValueError, match="flows\\[0\\]"):
            summary_image(torch.rand(3, 8, 8), [torch.zeros(2, 4, 4)], np.ones((8, 8)))


class TestWriteSummary:
    def test_png_readable(self, tmp_path):
        p = write_summary(tmp_path / "s.png", torch.rand(3, 16, 20), [torch.zeros(2, 16, 20)], np.ones((16, 20)))
        assert cv2.imread(str(p)).shape[1] == 60
