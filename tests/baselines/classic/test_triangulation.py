import pytest
import torch

from baselines.classic import triangulate_matches
from tests.baselines.classic._geometry import make_matches


class TestTriangulateMatches:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_exact(self, dtype):
        ps, pt, X, K, R, t = make_matches(50, dtype=dtype)
        X_est, finite = triangulate_matches(ps, pt, K, R, t)
        assert finite.all()
        rel = ((X_est - X).norm(dim=1) / X.norm(dim=1)).max()
        assert rel < (1e-3 if dtype == torch.float32 else 1e-9), f"max relative point error {rel:.2e}"

    def test_scale_follows_translation(self):
        ps, pt, X, K, R, t = make_matches(20)
        X2, _ = triangulate_matches(ps, pt, K, R, 2.5 * t)
        assert torch.allclose(X2, 2.5 * X, rtol=1e-8)

    def test_pure_rotation_is_infinite_and_finite_valued(self):
        ps, pt, X, K, R, _ = make_matches(20)
        from fmgeo import project_points

        pt_rot = project_points((X @ R.T)[None], K[None])[0]
        X_est, finite = triangulate_matches(ps, pt_rot, K, R, torch.zeros(3, dtype=R.dtype))
        assert torch.isfinite(X_est).all()
        assert not finite.any(), "points of a pure rotation should be at infinity"
