"""PNG panels and colour maps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fmnet.train import colorize_flow, colorize_scalar, training_panel, write_png


class TestColorizeFlow:
    def test_zero_is_white_and_directions_differ(self):
        f = torch.zeros(2, 4, 8)
        f[0, :, 4:] = 3.0  # right
        f[1, 2:, :4] = 3.0  # down
        rgb = colorize_flow(f)
        assert rgb.shape == (4, 8, 3) and np.allclose(rgb[0, 0], 1.0), "zero flow must be white"
        assert not np.allclose(rgb[0, 5], rgb[3, 1]), "different directions must get different colours"
        assert rgb.min() >= 0 and rgb.max() <= 1


class TestColorizeScalar:
    def test_invalid_black_and_range(self):
        v = torch.linspace(0, 1, 16).reshape(4, 4)
        valid = torch.ones(4, 4, dtype=torch.bool)
        valid[0, 0] = False
        rgb = colorize_scalar(v, valid)
        assert np.all(rgb[0, 0] == 0) and rgb.shape == (4, 4, 3)
        assert rgb[3, 3].sum() > rgb[1, 0].sum(), "larger values must be brighter"

    def test_nan_is_invalid(self):
        v = torch.tensor([[float("nan"), 1.0], [2.0, 3.0]])
        assert np.all(colorize_scalar(v, heat=True)[0, 0] == 0)


class TestTrainingPanel:
    @pytest.mark.parametrize("with_depth", [True, False])
    def test_shape_and_png(self, tmp_path, with_depth):
        H, W = 8, 12
        depth = torch.rand(H, W) + 1 if with_depth else None
        panel = training_panel(torch.rand(3, H, W), torch.randn(2, H, W), depth, torch.rand(H, W) + 1,
                               torch.randn(2, H, W))
        assert panel.shape == (H, 4 * W, 3) and panel.dtype == np.uint8
        assert panel[:, 3 * W:].any(), "the error tile is empty"
        import cv2

        path = write_png(tmp_path / "p" / "x.png", panel)
        back = cv2.imread(str(path))[..., ::-1]
        assert np.array_equal(back, panel), "PNG round trip changed the panel"
