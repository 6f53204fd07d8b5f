"""The rotation-only model: exact recovery, robustness to outliers, transfer error, dtypes and batches."""

import math

import pytest
import torch

import fmgeo


def _pure_rotation(B=2, N=300, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(B, 3, generator=g, dtype=dtype) * 0.1
    R = fmgeo.axis_angle_to_matrix(w)
    x1 = (torch.rand(B, N, 2, generator=g, dtype=dtype) - 0.5) * 1.2
    p = torch.cat([x1, torch.ones(B, N, 1, dtype=dtype)], -1) @ R.transpose(-2, -1)
    return x1, p[..., :2] / p[..., 2:], R


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exact_recovery(dtype):
    x1, x2, R = _pure_rotation(dtype=dtype)
    Rh = fmgeo.rotation_from_correspondences(x1, x2)
    assert Rh.dtype == dtype and Rh.shape == (2, 3, 3)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    assert float(fmgeo.rotation_error_deg(Rh.double(), R.double()).max()) < tol * 100
    assert float(fmgeo.rotation_transfer_error(x1, x2, Rh).max()) < tol


def test_robust_to_outliers():
    x1, x2, R = _pure_rotation(N=400)
    g = torch.Generator().manual_seed(1)
    bad = torch.rand(2, 400, generator=g) < 0.3
    x2 = torch.where(bad[..., None], x2 + torch.randn(2, 400, 2, generator=g, dtype=x2.dtype) * 0.1, x2)
    Rh = fmgeo.rotation_from_correspondences(x1, x2, iterations=6)
    assert float(fmgeo.rotation_error_deg(Rh, R).max()) < 0.05
    plain = fmgeo.rotation_from_correspondences(x1, x2, iterations=0)
    assert float(fmgeo.rotation_error_deg(plain, R).max()) > float(fmgeo.rotation_error_deg(Rh, R).max())


def test_translation_leaves_a_residual():
    """Correspondences of a translating camera over varying depth do not fit any rotation."""
    g = torch.Generator().manual_seed(2)
    x1 = (torch.rand(1, 500, 2, generator=g, dtype=torch.float64) - 0.5)
    depth = 1 + 4 * torch.rand(1, 500, 1, generator=g, dtype=torch.float64)
    X = torch.cat([x1, torch.ones(1, 500, 1, dtype=torch.float64)], -1) * depth
    Xt = X + torch.tensor([0.2, 0.0, 0.0], dtype=torch.float64)
    x2 = Xt[..., :2] / Xt[..., 2:]
    R = fmgeo.rotation_from_correspondences(x1, x2)
    assert float(fmgeo.rotation_transfer_error(x1, x2, R).median()) > 0.01


def test_weights_and_behind_camera():
    x1, x2, R = _pure_rotation(B=1, N=50)
    w = torch.ones(1, 50, dtype=torch.float64)
    w[0, :10] = 0
    x2b = x2.clone()
    x2b[0, :10] += 5.0  # corrupted but weighted out
    Rh = fmgeo.rotation_from_correspondences(x1, x2b, weights=w, iterations=0)
    assert float(fmgeo.rotation_error_deg(Rh, R)) < 1e-6
    flip = fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, math.pi, 0.0]], dtype=torch.float64))
    err = fmgeo.rotation_transfer_error(x1, x2, flip)
    assert torch.isfinite(err).all() and float(err.min()) == 1e6


def test_shapes_checked():
    with pytest.raises(ValueError, match=r"\(B, N, 2\)"):
        fmgeo.rotation_from_correspondences(torch.zeros(1, 5, 3), torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="weights"):
        fmgeo.rotation_from_correspondences(torch.zeros(1, 5, 2), torch.zeros(1, 5, 2), weights=torch.ones(5))
