import pytest
import torch

import fmgeo
from baselines.classic import RansacConfig, fundamental_ransac, sampson_error_sq
from baselines.classic.ransac import fundamental_from_motion
from tests.baselines.classic._geometry import make_matches


def _with_outliers(n=300, frac=0.4, seed=0, noise=0.3):
    ps, pt, _, K, R, t = make_matches(n, seed=seed, noise=noise)
    g = torch.Generator().manual_seed(seed)
    n_out = int(frac * n)
    out = torch.randperm(n, generator=g)[:n_out]
    pt = pt.clone()
    pt[out] = torch.rand(n_out, 2, generator=g, dtype=pt.dtype) * torch.tensor([320.0, 256.0], dtype=pt.dtype)
    is_out = torch.zeros(n, dtype=torch.bool)
    is_out[out] = True
    # a random "outlier" may land near its epipolar line by chance; count those as inliers
    F = fundamental_from_motion(R, t, K)
    is_out &= sampson_error_sq(ps, pt, F[None])[0] > 9.0
    return ps, pt, ~is_out, K, R, t


class TestFundamentalRansac:
    @pytest.mark.parametrize("use_K", [False, True])
    def test_finds_inliers(self, use_K):
        ps, pt, truth, K, R, t = _with_outliers()
        res = fundamental_ransac(ps, pt, RansacConfig(threshold=1.5), K=K if use_K else None)
        tp = (res.inliers & truth).sum().item()
        precision = tp / max(1, res.inliers.sum().item())
        recall = tp / truth.sum().item()
        assert precision > 0.97 and recall > 0.9, f"precision {precision:.3f}, recall {recall:.3f}"
        F_gt = fundamental_from_motion(R, t, K)
        err = sampson_error_sq(ps[truth], pt[truth], res.F[None]).sqrt().median()
        ref = sampson_error_sq(ps[truth], pt[truth], F_gt[None]).sqrt().median()
        assert err < 1.5 * ref + 0.05, f"median Sampson of the inliers {err:.3f} px vs {ref:.3f} px for the true F"

    def test_reproducible(self):
        ps, pt, *_ = _with_outliers(seed=3)
        a = fundamental_ransac(ps, pt, RansacConfig(seed=5))
        b = fundamental_ransac(ps, pt, RansacConfig(seed=5))
        assert torch.equal(a.inliers, b.inliers) and torch.allclose(a.F, b.F)

    def test_opencv_consensus_refit_by_eight_point(self):
        """OpenCV's USAC finds the consensus; the reported F is the kornia 8-point refit (rank 2, refits > 0)."""
        ps, pt, *_ = make_matches(100, noise=0.1)
        res = fundamental_ransac(ps, pt)
        assert res.inliers.all() and res.iterations >= 1
        assert torch.linalg.matrix_rank(res.F).item() == 2

    def test_no_model(self):
        """Points without epipolar structure: USAC's consensus (if any) is small, never the whole set."""
        g = torch.Generator().manual_seed(0)
        ps, pt = torch.rand(60, 2, generator=g) * 300, torch.rand(60, 2, generator=g) * 300
        res = fundamental_ransac(ps, pt, RansacConfig(threshold=0.5))
        assert res.inliers.sum() < 40

    @pytest.mark.parametrize("shape_src,shape_tgt", [((7, 2), (7, 2)), ((10, 3), (10, 3)), ((10, 2), (9, 2))])
    def test_bad_input(self, shape_src, shape_tgt):
        with pytest.raises(ValueError, match="pts_src"):
            fundamental_ransac(torch.rand(shape_src), torch.rand(shape_tgt))


class TestFundamentalFromMotion:
    def test_matches_fmgeo(self):
        _, _, _, K, R, t = make_matches(5)
        a = fundamental_from_motion(R, t, K)
        b = fmgeo.fundamental_from_pose(K[None], K[None], R[None], t[None])[0]
        assert torch.allclose(a / a.norm(), b / b.norm(), atol=1e-12)
