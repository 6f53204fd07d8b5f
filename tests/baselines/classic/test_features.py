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

    @staticmethod
    def _brute_force(a, b, ratio, mutual):
        d = np.sqrt(((a[:, None].astype(np.float64) - b[None].astype(np.float64)) ** 2).sum(-1))
        o = np.argsort(d, axis=1)
        r = np.arange(len(a))
        keep = d[r, o[:, 0]] < ratio * d[r, o[:, 1]]
        if mutual:
            keep &= d.argmin(0)[o[:, 0]] == r
        return {(int(i), int(o[i, 0])) for i in np.flatnonzero(keep)}

    @pytest.mark.parametrize("mutual", [True, False])
    @pytest.mark.parametrize("block", [7, 1024])
    def test_same_as_brute_force(self, mutual, block, monkeypatch):
        # the distance matrix by a product, in row blocks (block 7: the column minima cross blocks), gives the
        # matches of the exact distances; the descriptors' norms are not 1 (raw SIFT), the targets 3x the sources
        import baselines.classic.features as features

        rng = np.random.default_rng(1)
        a = (255 * rng.random((60, 128))).astype(np.float32)
        b = np.concatenate([a + 20 * rng.standard_normal(a.shape), 255 * rng.random((120, 128))]).astype(np.float32)
        b = b[rng.permutation(len(b))]
        nearest = features._nearest_neighbours
        monkeypatch.setattr(features, "_nearest_neighbours", lambda x, y: nearest(x, y, block=block))
        m = match_descriptors(a, b, ratio=0.9, mutual=mutual)
        assert m.dtype == np.int64 and m.shape[1] == 2
        want = self._brute_force(a, b, 0.9, mutual)
        assert len(want) > 20 and {tuple(map(int, p)) for p in m} == want

    def test_ratio_boundary_exact(self):
        # d1 / d2 = 0.8 (1 - 1e-7) and 0.8 (1 + 1e-7): kept and rejected as the exact distances say, not as the
        # product's float32 rounding (of about 1e-7 relative) would
        rng = np.random.default_rng(2)
        a = np.zeros((2, 128), np.float32)
        a[:, 0] = 1.0
        u, w = rng.standard_normal(128), rng.standard_normal(128)
        u[0] = w[0] = 0
        u, w = u / np.linalg.norm(u), w / np.linalg.norm(w)
        out = []
        for f in (1 - 2e-7, 1 + 2e-7):
            b = np.stack([a[0] + 0.3 * 0.8 * f * u, a[0] + 0.3 * w]).astype(np.float32)
            d = np.linalg.norm(b.astype(np.float64) - a[0].astype(np.float64), axis=1)
            out.append((d[0] < 0.8 * d[1], len(match_descriptors(a[:1].repeat(2, 0), b, 0.8, mutual=False)) > 0))
        assert [o[0] for o in out] == [o[1] for o in out], out

    def test_descriptor_length_mismatch(self):
        with pytest.raises(ValueError, match="descriptors"):
            match_descriptors(np.zeros((5, 128), np.float32), np.zeros((5, 64), np.float32))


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
