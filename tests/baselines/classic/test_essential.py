import pytest
import torch

import fmgeo
from baselines.classic import essential_from_fundamental_k, pose_candidates_from_essential, pose_from_essential
from baselines.classic.ransac import fundamental_from_motion
from tests.baselines.classic._geometry import make_matches


class TestEssentialFromFundamentalK:
    def test_singular_values(self):
        _, _, _, K, R, t = make_matches(5)
        E = essential_from_fundamental_k(fundamental_from_motion(R, t, K) * 123.0, K)
        S = torch.linalg.svdvals(E)
        assert torch.allclose(S, torch.tensor([1.0, 1.0, 0.0], dtype=S.dtype), atol=1e-9), f"singular values {S}"


class TestPoseCandidatesFromEssential:
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_contains_truth(self, seed):
        _, _, _, K, R, t = make_matches(5, seed=seed)
        Rs, ts = pose_candidates_from_essential(essential_from_fundamental_k(fundamental_from_motion(R, t, K), K))
        assert Rs.shape == (4, 3, 3) and ts.shape == (4, 3)
        r_err = fmgeo.rotation_error_deg(Rs, R.expand(4, 3, 3))
        t_err = fmgeo.translation_error_deg(ts, t.expand(4, 3))
        assert ((r_err < 1e-6) & (t_err < 1e-6)).sum() == 1, f"rotation errors {r_err}, translation errors {t_err}"
        assert torch.allclose(torch.det(Rs), torch.ones(4, dtype=Rs.dtype))


class TestPoseFromEssential:
    @pytest.mark.parametrize("seed", [0, 1, 2, 3])
    def test_cheirality_picks_truth(self, seed):
        ps, pt, _, K, R, t = make_matches(60, seed=seed, noise=0.2)
        E = essential_from_fundamental_k(fundamental_from_motion(R, t, K), K)
        R_est, t_est, n_front = pose_from_essential(E, K, ps, pt)
        assert n_front >= 55, f"only {n_front} of 60 points in front"
        assert fmgeo.rotation_error_deg(R_est, R) < 1e-6
        assert fmgeo.translation_error_deg(t_est, t) < 1e-6
