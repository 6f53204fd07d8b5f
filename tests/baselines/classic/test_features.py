import numpy as np
import pytest
import torch

from baselines.classic import SiftConfig, match_descriptors, sift_features, sift_matches
from tests.baselines.conftest import textureless, to_tensor


class TestSiftFeatures:
    def test_smoke_textured(self, room):
        f = sift_features(room.source)
        assert len(f) > 300, f"only {len(f)} keypoints on a textured render"
        assert f.keypoints.shape == (len(f), 2) and f.descriptors.shape == (len(f), 128)
        H, W = room.source.shape[:2]
        assert (f.keypoints >= -0.5).all() and (f.keypoints[:, 0] <= W).all() and (f.keypoints[:, 1] <= H).all()

    def test_textureless_has_none(self):
        assert len(sift_features(textureless())) == 0

    def test_uint8_and_tensor_agree(self, room):
        a = sift_features(room.source)
        b = sift_features(to_tensor(room.source))
        assert abs(len(a) - len(b)) <= 0.02 * len(a), f"{len(a)} vs {len(b)} keypoints for the same image"

    def test_max_features(self, room):
        f = sift_features(room.source, SiftConfig(max_features=100))
        assert len(f) <= 110, f"{len(f)} keypoints with max_features=100"

    def test_root_sift_normalised(self, room):
        d = sift_features(room.source).descriptors
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-3)

    @pytest.mark.parametrize("bad", [np.zeros((5, 5, 3), np.uint8), np.zeros((32, 32, 4), np.uint8),
                                     torch.zeros(2, 32, 32), "image"])
    def test_bad_input(self, bad):
        with pytest.raises(ValueError, match="image"):
            sift_features(bad)

    def test_non_finite(self):
        x = torch.rand(3, 32, 32)
        x[0, 0, 0] = float("nan")
        with pytest.raises(ValueError, match="non-finite"):
            sift_features(x)


class TestMatchDescriptors:
    def test_self_matching_is_identity(self, room):
        d = sift_features(room.source).descriptors
        m = match_descriptors(d, d, ratio=0.99, mutual=True)
        # duplicated keypoints (same location, several orientations) are ambiguous; the rest map to themselves
        assert len(m) > 0.5 * len(d), f"only {len(m)} of {len(d)} self matches"
        assert (m[:, 0] == m[:, 1]).all(), "a descriptor matched another one than itself"

    def test_ratio_rejects_ambiguous(self):
        rng = np.random.default_rng(0)
        a = rng.random((50, 128)).astype(np.float32)
        e = np.float32(0.01) * rng.standard_normal((50, 128)).astype(np.float32)
        b = np.concatenate([a + e, a - e])  # every match has an equally good twin
        assert len(match_descriptors(a, b, ratio=0.8, mutual=False)) == 0

    def test_empty(self):
        assert match_descriptors(np.zeros((0, 128), np.float32), np.zeros((5, 128), np.float32)).shape == (0, 2)


class TestSiftMatches:
    def test_shifted_image(self, room):
        shift = 7
        a = room.source
        b = np.roll(a, shift, axis=1)
        ps, pt = sift_matches(a, b)
        assert len(ps) > 200, f"only {len(ps)} matches"
        d = pt - ps
        inside = ps[:, 0] < a.shape[1] - shift - 4
        err = np.abs(d[inside] - np.array([shift, 0.0]))
        assert np.median(err) < 0.05, f"median displacement error {np.median(err):.3f} px"
