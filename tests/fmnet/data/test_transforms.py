import numpy as np
import pytest
import torch

import fmgeo
from fmnet.data import PhotometricAugmentation, resize_crop, resize_depth


def _K():
    return np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])


class TestResizeCrop:
    @pytest.mark.parametrize("mode", ["crop", "resize"])
    def test_projection_is_preserved(self, mode):
        # a 3D point projects to the same place in the resized image as the resized pixel position
        img = np.random.default_rng(0).random((96, 128, 3)).astype(np.float32)
        out, K2, _ = resize_crop(img, _K(), (48, 40), mode=mode)
        assert out.shape == (40, 48, 3)
        X = np.array([0.3, -0.2, 2.0])
        u, v = (_K() @ X)[:2] / X[2]
        u2, v2 = (K2 @ X)[:2] / X[2]
        if mode == "resize":
            sx, sy = 48 / 128, 40 / 96
            assert abs(u2 - (sx * (u + 0.5) - 0.5)) < 1e-9 and abs(v2 - (sy * (v + 0.5) - 0.5)) < 1e-9
        else:
            s = 40 / 96  # covers the height; width 128 * s = 53.3 -> 53, crop 2 px left
            x0 = (round(128 * s) - 48) // 2
            assert abs(u2 - (round(128 * s) / 128 * (u + 0.5) - 0.5 - x0)) < 1e-9
            assert abs(K2[0, 0] - K2[1, 1] * (round(128 * s) / 128) / (40 / 96)) < 1e-9

    def test_matches_fmgeo_scale(self):
        img = np.zeros((96, 128, 3), np.float32)
        _, K2, _ = resize_crop(img, _K(), (64, 48))
        ref = fmgeo.scale_intrinsics(torch.tensor(_K())[None], 0.5, 0.5)[0].numpy()
        np.testing.assert_allclose(K2, ref)

    def test_depth_and_bad(self):
        img = np.zeros((96, 128, 3), np.float32)
        d = np.ones((96, 128), np.float32)
        _, _, d2 = resize_crop(img, _K(), (64, 48), d)
        assert d2.shape == (48, 64) and np.allclose(d2, 1)
        with pytest.raises(ValueError, match="depth size"):
            resize_crop(img, _K(), (64, 48), np.ones((10, 10), np.float32))
        with pytest.raises(ValueError, match="mode"):
            resize_crop(img, _K(), (64, 48), mode="stretch")


class TestResizeDepth:
    def test_edges_invalidated(self):
        d = np.full((8, 8), 2.0, np.float32)
        d[:, 3:] = 10.0  # edge inside the 2x2 block of output column 1
        out = resize_depth(d, (4, 4))
        assert (out[:, 0] == 2).all() and (out[:, 2:] == 10).all()
        assert (out[:, 1] == 0).all(), "a block straddling a depth edge must be invalid, not averaged"

    def test_invalid_propagates(self):
        d = np.full((4, 4), 3.0, np.float32)
        d[0, 0] = 0
        out = resize_depth(d, (2, 2))
        assert out[0, 0] == 0 and out[1, 1] == 3


class TestPhotometricAugmentation:
    def test_range_and_change(self):
        aug = PhotometricAugmentation(generator=torch.Generator().manual_seed(0))
        s = {"source": torch.rand(3, 16, 16), "targets": torch.rand(2, 3, 16, 16), "depth": torch.ones(1, 16, 16)}
        out = aug(s)
        assert out["source"].shape == (3, 16, 16) and out["targets"].shape == (2, 3, 16, 16)
        assert out["source"].min() >= 0 and out["targets"].max() <= 1
        assert not torch.equal(out["source"], s["source"]) and out["depth"] is s["depth"]

    def test_identity_ranges(self):
        aug = PhotometricAugmentation((1, 1), (1, 1), (1, 1), (1, 1), (0, 0))
        x = torch.rand(2, 3, 8, 8)
        assert torch.allclose(aug.images(x), x, atol=1e-6)

    def test_bad(self):
        with pytest.raises(ValueError, match="gamma"):
            PhotometricAugmentation(gamma=(1.2, 0.8))
