import pytest
import torch

import fmgeo
from baselines.classic import fundamental_from_matches, sampson_error_sq
from tests.baselines.classic._geometry import make_matches


def _normalised(F):
    return F / F.flatten(-2).norm(dim=-1)[..., None, None]


class TestFundamentalFromMatches:
    @pytest.mark.parametrize("batch", [1, 4])
    def test_shape_and_recovery(self, batch):
        sets = [make_matches(20, seed=s) for s in range(batch)]
        ps = torch.stack([s[0] for s in sets])
        pt = torch.stack([s[1] for s in sets])
        F = fundamental_from_matches(ps, pt)
        assert F.shape == (batch, 3, 3)
        F_gt = torch.stack([fmgeo.fundamental_from_pose(s[3][None], s[3][None], s[4][None], s[5][None])[0]
                            for s in sets])
        a, b = _normalised(F), _normalised(F_gt)
        sign = torch.sign((a * b).sum(dim=(-1, -2)))[:, None, None]
        err = (a - sign * b).abs().max()
        assert err < 1e-6, f"8-point F differs from the true F by {err:.2e} (normalised entries)"

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtypes(self, dtype):
        ps, pt, *_ = make_matches(50, dtype=dtype)
        F = fundamental_from_matches(ps[None], pt[None])
        assert F.dtype == dtype
        e = sampson_error_sq(ps, pt, F)
        assert e.sqrt().max() < (1e-2 if dtype == torch.float32 else 1e-6), f"max Sampson {e.sqrt().max():.2e}"

    def test_rank_two(self):
        ps, pt, *_ = make_matches(30, noise=0.5)
        S = torch.linalg.svdvals(fundamental_from_matches(ps[None], pt[None])[0])
        assert S[2] / S[0] < 1e-8, f"smallest singular value ratio {S[2] / S[0]:.2e}"


class TestSampsonErrorSq:
    def test_zero_on_exact_matches(self):
        ps, pt, _, K, R, t = make_matches(100)
        F = fmgeo.fundamental_from_pose(K[None], K[None], R[None], t[None])
        assert sampson_error_sq(ps, pt, F).max() < 1e-12

    def test_grows_with_offset_across_the_line(self):
        ps, pt, _, K, R, t = make_matches(100)
        F = fmgeo.fundamental_from_pose(K[None], K[None], R[None], t[None])
        lines = torch.cat([ps, torch.ones(100, 1, dtype=ps.dtype)], 1) @ F[0].T
        normal = lines[:, :2] / lines[:, :2].norm(dim=1, keepdim=True)
        moved = pt + 2.0 * normal
        e = sampson_error_sq(ps, moved, F)[0].sqrt()
        # constraint value 2 |l_12| over the gradient norm sqrt(|F x_s|_12^2 + |F^T x_t|_12^2)
        a = lines[:, :2].norm(dim=1)
        b = (torch.cat([moved, torch.ones(100, 1, dtype=ps.dtype)], 1) @ F[0])[:, :2].norm(dim=1)
        expected = 2.0 * a / (a**2 + b**2).sqrt()
        assert torch.allclose(e, expected, rtol=1e-9), f"max deviation {(e - expected).abs().max():.2e}"
        assert (e <= 2.0 + 1e-9).all(), "Sampson distance exceeds the one-image distance"

    def test_batch_broadcast_and_nan(self):
        ps, pt, _, K, R, t = make_matches(10)
        F = fmgeo.fundamental_from_pose(K[None], K[None], R[None], t[None]).expand(3, 3, 3).clone()
        F[1] = float("nan")
        e = sampson_error_sq(ps, pt, F)
        assert e.shape == (3, 10)
        assert torch.isinf(e[1]).all() and torch.isfinite(e[[0, 2]]).all()
