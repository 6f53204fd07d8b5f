"""The first-order pose uncertainty: it predicts the spread of the solved pose under independent noise (Monte Carlo),
says "undetermined" where the correspondences leave a direction free, and refuses bad inputs."""

from __future__ import annotations

import math

import pytest
import torch

import fmgeo

F = 500.0  # focal length in pixels, for the noise level


def _scene(batch: int, n: int, t_dir: tuple[float, float, float], noise_px: float, seed: int = 0,
           dtype: torch.dtype = torch.float64):
    """Calibrated correspondences of one random scene seen ``batch`` times with independent Gaussian pixel noise."""
    g = torch.Generator().manual_seed(seed)
    X = torch.cat([torch.rand(1, n, 2, generator=g) * 4 - 2, torch.rand(1, n, 1, generator=g) * 6 + 4], -1)
    X = X.double().expand(batch, n, 3)
    R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.02, -0.05, 0.01]], dtype=torch.float64)).expand(batch, 3, 3)
    t = torch.tensor(t_dir, dtype=torch.float64)
    t = (t / t.norm() * 0.3)[None].expand(batch, 3)
    Xt = X @ R.transpose(1, 2) + t[:, None]
    x1, x2 = X[..., :2] / X[..., 2:], Xt[..., :2] / Xt[..., 2:]
    s = noise_px / F
    x1 = x1 + s * torch.randn(x1.shape, generator=g, dtype=torch.float64)
    x2 = x2 + s * torch.randn(x2.shape, generator=g, dtype=torch.float64)
    return x1.to(dtype), x2.to(dtype), R, t


def test_predicts_the_spread_of_the_solve():
    """400 noise draws of one sideways scene: the RMS errors of the refined solve match the predicted RMS."""
    x1, x2, R, t = _scene(400, 300, (1.0, 0.1, 0.05), 0.5)
    Rh, th = fmgeo.pose_from_correspondences(x1, x2, refine_steps=20, sigma=1e-4)
    u = fmgeo.pose_covariance(x1, x2, Rh, th, sigma=1e-4)
    for err, sig in ((fmgeo.rotation_error_deg(Rh, R), u.rotation_sigma_deg),
                     (fmgeo.translation_error_deg(th, t), u.translation_sigma_deg)):
        ratio = float(err.pow(2).mean().sqrt() / sig.pow(2).mean().sqrt())
        assert 0.75 < ratio < 1.33, ratio
    # more noise, more spread; more points, less
    x1b, x2b, _, _ = _scene(4, 300, (1.0, 0.1, 0.05), 2.0)
    x1c, x2c, _, _ = _scene(4, 1200, (1.0, 0.1, 0.05), 0.5)
    ub = fmgeo.pose_covariance(x1b, x2b, R[:4], t[:4])
    uc = fmgeo.pose_covariance(x1c, x2c, R[:4], t[:4])
    assert float(ub.translation_sigma_deg.mean()) > 3 * float(u.translation_sigma_deg.mean())
    assert float(uc.translation_sigma_deg.mean()) < 0.7 * float(u.translation_sigma_deg.mean())


def test_robust_to_outliers():
    """A fifth of the matches off by 20 px: the Cauchy weights keep the prediction near the inliers' spread."""
    x1, x2, R, t = _scene(200, 300, (1.0, 0.1, 0.05), 0.5, seed=3)
    g = torch.Generator().manual_seed(4)
    bad = torch.rand(x2.shape[:2], generator=g) < 0.2
    x2o = torch.where(bad[..., None], x2 + 20 / F * torch.randn(x2.shape, generator=g, dtype=x2.dtype), x2)
    Rh, th = fmgeo.pose_from_correspondences(x1, x2o, refine_steps=20, sigma=1e-4)
    u = fmgeo.pose_covariance(x1, x2o, Rh, th, sigma=1e-4)
    ratio = float(fmgeo.translation_error_deg(th, t).median() / u.translation_sigma_deg.median())
    assert 0.5 < ratio < 2.0, ratio


def test_pure_rotation_leaves_the_translation_free():
    x1, _, R, _ = _scene(2, 200, (1.0, 0.0, 0.0), 0.0)
    h = torch.cat([x1, torch.ones_like(x1[..., :1])], -1) @ R.transpose(1, 2)
    x2 = h[..., :2] / h[..., 2:]
    u = fmgeo.pose_covariance(x1, x2, R, torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64))
    assert u.translation_sigma_deg.tolist() == [180.0, 180.0]
    assert bool((u.rotation_sigma_deg < 1.0).all()) and bool(torch.isfinite(u.covariance).all())


def test_no_weight_is_undetermined():
    x1, x2, R, t = _scene(2, 50, (1.0, 0.1, 0.05), 0.5)
    w = torch.ones(2, 50, dtype=torch.float64)
    w[1] = 0.0
    u = fmgeo.pose_covariance(x1, x2, R, t, weights=w)
    assert float(u.rotation_sigma_deg[0]) < 1.0 and float(u.translation_sigma_deg[0]) < 10.0
    assert u.rotation_sigma_deg[1].item() == 180.0 and u.translation_sigma_deg[1].item() == 180.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes_and_dtypes(dtype):
    x1, x2, R, t = _scene(3, 40, (1.0, 0.2, 0.1), 0.5, dtype=dtype)
    u = fmgeo.pose_covariance(x1, x2, R.to(dtype), t.to(dtype))
    assert u.covariance.shape == (3, 5, 5) and u.covariance.dtype == torch.float64
    assert u.rotation_sigma_deg.shape == (3,) and u.rotation_sigma_deg.dtype == dtype
    assert torch.allclose(u.covariance, u.covariance.transpose(1, 2))
    assert bool((torch.linalg.eigvalsh(u.covariance) > -1e-18).all())  # positive semi-definite


def test_from_flow_matches_the_correspondences():
    """A rigid flow with noise: the flow version is the correspondence version on the same (strided) pixels."""
    H, W = 48, 64
    K = torch.tensor([[[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, 0.03, 0.01]], dtype=torch.float64))
    t = torch.tensor([[0.3, 0.05, 0.02]], dtype=torch.float64)
    u_ = torch.linspace(-1, 1, W, dtype=torch.float64)[None, None, None]
    depth = (4.0 + 2.0 * u_ * u_).expand(1, 1, H, W)
    g = torch.Generator().manual_seed(0)
    flow = fmgeo.rigid_flow(depth, K, R, t) + 0.5 * torch.randn(1, 2, H, W, generator=g, dtype=torch.float64)
    uf = fmgeo.pose_uncertainty_from_flow(flow, K, R, t, max_points=0)
    grid = fmgeo.pixel_grid(H, W, dtype=torch.float64).flatten(2)
    ones = torch.ones(1, 1, H * W, dtype=torch.float64)
    Kinv = torch.linalg.inv(K)
    x1 = (Kinv @ torch.cat([grid, ones], 1))[:, :2].transpose(1, 2)
    x2 = (Kinv @ torch.cat([grid + flow.flatten(2), ones], 1))[:, :2].transpose(1, 2)
    inside = ((grid + flow.flatten(2))[:, 0].clamp(0, W - 1) == (grid + flow.flatten(2))[:, 0]) & \
             ((grid + flow.flatten(2))[:, 1].clamp(0, H - 1) == (grid + flow.flatten(2))[:, 1])
    uc = fmgeo.pose_covariance(x1, x2, R, t, weights=inside.double(), sigma=1.0 / 60.0)
    assert torch.allclose(uf.covariance, uc.covariance, rtol=1e-9, atol=0)
    assert 0 < float(uf.translation_sigma_deg) < 10 and math.isfinite(float(uf.rotation_sigma_deg))


def test_non_finite_points_count_for_nothing():
    x1, x2, R, t = _scene(1, 60, (1.0, 0.1, 0.05), 0.5)
    ref = fmgeo.pose_covariance(x1[:, :50], x2[:, :50], R, t)
    x2b = x2.clone()
    x2b[:, 50:] = float("nan")
    x2b[:, 55:, 0] = float("inf")
    u = fmgeo.pose_covariance(x1, x2b, R, t)
    assert torch.allclose(u.covariance, ref.covariance, rtol=1e-9, atol=0)


def test_bad_inputs_are_refused():
    x1, x2, R, t = _scene(2, 20, (1.0, 0.1, 0.05), 0.5)
    with pytest.raises(ValueError, match="R must be"):
        fmgeo.pose_covariance(x1, x2, R[:1], t)
    with pytest.raises(ValueError, match="non-zero"):
        fmgeo.pose_covariance(x1, x2, R, torch.zeros(2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="non-finite"):
        fmgeo.pose_covariance(x1, x2, R, torch.full((2, 3), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError):
        fmgeo.pose_covariance(x1[:, :5], x2[:, :5], R, t)  # fewer than 8 correspondences
    with pytest.raises(ValueError, match="weights must be"):
        fmgeo.pose_uncertainty_from_flow(torch.zeros(1, 2, 8, 8), torch.tensor([[[8.0, 0, 4], [0, 8, 4], [0, 0, 1]]]),
                                         R[:1], t[:1], weights=torch.ones(1, 8, 8))
