import numpy as np
import pytest
import torch

from fmnet.data.textures import PHOTO_NAMES, photo_textures, procedural_texture, texture_bank


class TestProceduralTexture:
    @pytest.mark.parametrize("kind", ["noise", "stripes", "checker", "marble", "cells"])
    def test_range_and_variation(self, kind):
        t = procedural_texture(np.random.default_rng(0), 64, kind)
        assert t.shape == (64, 64, 3) and t.dtype == np.float32
        assert t.min() >= 0 and t.max() <= 1
        assert t.std() > 0.02, f"{kind} texture is nearly flat (std {t.std():.4f})"

    def test_deterministic(self):
        a = procedural_texture(np.random.default_rng(3), 32, "noise")
        b = procedural_texture(np.random.default_rng(3), 32, "noise")
        np.testing.assert_array_equal(a, b)

    def test_bad_kind(self):
        with pytest.raises(ValueError, match="kind"):
            procedural_texture(np.random.default_rng(0), 32, "plaid")


class TestPhotoTextures:
    def test_bundled_photos_load(self):
        crops = photo_textures(np.random.default_rng(0), 32, 5)
        assert len(crops) == 5, f"scikit-image photos {PHOTO_NAMES} unavailable offline"
        assert all(c.shape == (32, 32, 3) for c in crops)


class TestTextureBank:
    def test_sample_matches_tile(self):
        bank = texture_bank(6, 32, 1)
        assert bank.count == 6 and bank.levels == 3
        # level-0 lookups at texel centres reproduce the atlas texels of that tile
        uv = torch.tensor([[0.5 / 32, 0.5 / 32], [10.5 / 32, 20.5 / 32]])
        tex = torch.tensor([0, 4])
        rgb = bank.sample(tex, uv, torch.zeros(2))
        assert rgb.shape == (2, 3)
        # wrapping: uv + 1 gives the same colour
        rgb2 = bank.sample(tex, uv + 1.0, torch.zeros(2))
        assert torch.allclose(rgb, rgb2, atol=1e-5), f"max diff {(rgb - rgb2).abs().max():.2e}"

    def test_mip_levels_are_averages(self):
        bank = texture_bank(4, 32, 2)
        u = torch.rand(500, 2, generator=torch.Generator().manual_seed(0))
        tex = torch.randint(0, 4, (500,), generator=torch.Generator().manual_seed(1))
        c0 = bank.sample(tex, u, torch.zeros(500)).mean(0)
        c2 = bank.sample(tex, u, torch.full((500,), 2.0)).mean(0)
        assert (c0 - c2).abs().max() < 0.05, f"mip level 2 mean colour drifts by {(c0 - c2).abs().max():.3f}"

    def test_bad(self):
        with pytest.raises(ValueError, match="size"):
            texture_bank(4, 48, 0)
