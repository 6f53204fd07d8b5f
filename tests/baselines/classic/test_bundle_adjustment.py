import pytest
import torch

import fmgeo
from baselines.classic import BundleAdjustmentConfig, refine_two_view
from tests.baselines.classic._geometry import make_matches


class TestRefineTwoView:
    @pytest.mark.parametrize("seed", [0, 1])
    def test_recovers_motion_from_perturbed_start(self, seed):
        ps, pt, _, K, R, t = make_matches(300, seed=seed, noise=0.3)
        R0 = fmgeo.axis_angle_to_matrix(torch.tensor([0.01, -0.015, 0.01], dtype=R.dtype)) @ R
        t0 = t + torch.tensor([0.05, -0.04, 0.06], dtype=t.dtype)
        res = refine_two_view(R0, t0, ps, pt, K)
        r_err = fmgeo.rotation_error_deg(res.R, R)
        t_err = fmgeo.translation_error_deg(res.t, t)
        assert r_err < 0.2 and t_err < 1.0, f"rotation error {r_err:.3f} deg, translation error {t_err:.3f} deg"
        # the same optimum as when starting from the truth
        ref = refine_two_view(R, t, ps, pt, K)
        dr = fmgeo.rotation_error_deg(res.R, ref.R)
        dt = fmgeo.translation_error_deg(res.t, ref.t)
        assert dr < 1e-3 and dt < 1e-2, f"optimum differs from the one reached from the truth by {dr:.2e} / {dt:.2e} deg"
        assert res.error_after < res.error_before, f"{res.error_after:.3f} px after vs {res.error_before:.3f} before"
        # the optimum's mean residual is at the noise level (0.3 px per coordinate -> ~0.27 px per 2D residual)
        assert res.error_after < 0.4, f"mean reprojection error {res.error_after:.3f} px"
        assert abs(float(res.t.norm()) - 1.0) < 1e-12
        assert torch.allclose(res.R.T @ res.R, torch.eye(3, dtype=R.dtype), atol=1e-10)

    def test_depths_in_units_of_t(self):
        ps, pt, X, K, R, t = make_matches(100, noise=0.0)
        res = refine_two_view(R, t, ps, pt, K)
        assert torch.allclose(1.0 / res.inv_depth, X[:, 2], rtol=1e-6)
        assert torch.allclose(res.points, X, rtol=1e-6)

    def test_robust_to_a_gross_outlier(self):
        ps, pt, _, K, R, t = make_matches(200, noise=0.2)
        pt = pt.clone()
        pt[:5] += 40.0
        res = refine_two_view(R, t, ps, pt, K, BundleAdjustmentConfig(huber=1.0))
        assert fmgeo.rotation_error_deg(res.R, R) < 0.1 and fmgeo.translation_error_deg(res.t, t) < 1.0

    def test_bad_input(self):
        ps, pt, _, K, R, t = make_matches(10)
        with pytest.raises(ValueError, match="pts_src"):
            refine_two_view(R, t, ps[:4], pt[:4], K)
        with pytest.raises(ValueError, match="pts_src"):
            refine_two_view(R, t, ps, pt[:9], K)
        with pytest.raises(ValueError, match="translation"):
            refine_two_view(R, torch.zeros(3, dtype=t.dtype), ps, pt, K)
        bad = pt.clone()
        bad[0, 0] = float("nan")
        with pytest.raises(ValueError, match="pts_tgt"):
            refine_two_view(R, t, ps, bad, K)
