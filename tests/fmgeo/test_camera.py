"""Tests for fmgeo.camera: pixel grids, intrinsics scaling and checks, projection, back-projection."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as nnf

import fmgeo

from ._scenes import make_K, random_scene


class TestPixelGrid:
    def test_values(self):
        g = fmgeo.pixel_grid(3, 4)
        assert g.shape == (1, 2, 3, 4)
        for v in range(3):
            for u in range(4):
                assert g[0, :, v, u].tolist() == [u, v], f"pixel ({u}, {v}) has coordinates {g[0, :, v, u]}"

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype):
        assert fmgeo.pixel_grid(2, 2, dtype=dtype).dtype == dtype

    @pytest.mark.parametrize("H,W", [(0, 3), (3, -1), (2.0, 3)])
    def test_bad_size(self, H, W):
        with pytest.raises(ValueError, match="H|W"):
            fmgeo.pixel_grid(H, W)


class TestNormalizePixels:
    def test_corners_align_with_grid_sample(self):
        # With align_corners=True, sampling at the normalised pixel centres returns the image exactly.
        img = torch.randn(1, 3, 5, 7, dtype=torch.float64)
        pix = fmgeo.pixel_grid(5, 7, dtype=torch.float64).permute(0, 2, 3, 1)
        out = nnf.grid_sample(img, fmgeo.normalize_pixels(pix, 5, 7), align_corners=True)
        err = (out - img).abs().max().item()
        assert err < 1e-12, f"sampling at pixel centres differs from the image by {err}"

    def test_half_pixel_reads_average(self):
        img = torch.tensor([[[[1.0, 3.0]]]], dtype=torch.float64)
        p = torch.tensor([[[[0.5, 0.0]]]], dtype=torch.float64)
        out = nnf.grid_sample(img, fmgeo.normalize_pixels(p, 1, 2), align_corners=True)
        assert abs(out.item() - 2.0) < 1e-12, f"u = 0.5 reads {out.item()} instead of 2"


class TestScaleIntrinsics:
    @pytest.mark.parametrize("B", [1, 3])
    def test_matches_area_downsampling(self, B):
        # Project points at full resolution, average-pool the pixel-coordinate map by 2: the low-resolution pixel
        # centres must coincide with projections through scale_intrinsics(K, 0.5, 0.5).
        s = random_scene(1, B=B, H=8, W=10)
        X = fmgeo.unproject_depth(s.depth, s.K)  # (B, 3, 8, 10)
        pts_lo_area = nnf.avg_pool2d(fmgeo.pixel_grid(8, 10, dtype=X.dtype).expand(B, -1, -1, -1), 2)
        Klo = fmgeo.scale_intrinsics(s.K, 0.5, 0.5)
        # A low-res pixel centre, back-projected with Klo and re-projected with K, is the mean of its hi-res centres.
        ray_lo = torch.cat([fmgeo.pixel_grid(4, 5, dtype=X.dtype), torch.ones(1, 1, 4, 5, dtype=X.dtype)], 1)
        hi = (s.K @ torch.linalg.inv(Klo) @ ray_lo.flatten(2)).reshape(B, 3, 4, 5)[:, :2]
        err = (hi - pts_lo_area).abs().max().item()
        assert err < 1e-12, f"scaled intrinsics are off by {err} px"

    def test_identity(self):
        K = make_K(20, 21, 7.3, 4.1)
        assert torch.equal(fmgeo.scale_intrinsics(K, 1.0, 1.0), K)

    def test_formula(self):
        K = make_K(100, 80, 159.5, 127.5)
        K2 = fmgeo.scale_intrinsics(K, 0.25, 0.5)[0]
        expect = [[25.0, 0.0, 0.25 * 160 - 0.5], [0.0, 40.0, 0.5 * 128 - 0.5], [0.0, 0.0, 1.0]]
        assert torch.allclose(K2, torch.tensor(expect, dtype=K.dtype)), f"got {K2.tolist()}"

    @pytest.mark.parametrize("sx", [0, -1.0, float("inf"), "2"])
    def test_bad_scale(self, sx):
        with pytest.raises(ValueError, match="sx"):
            fmgeo.scale_intrinsics(make_K(1, 1, 0, 0), sx, 1.0)


class TestProjectPoints:
    @pytest.mark.parametrize("B", [1, 2])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_roundtrip_with_unproject(self, B, dtype):
        s = random_scene(2, B=B, H=6, W=7, dtype=dtype)
        X = fmgeo.unproject_depth(s.depth, s.K).flatten(2).transpose(1, 2)  # (B, N, 3)
        uv = fmgeo.project_points(X, s.K)
        ref = fmgeo.pixel_grid(6, 7, dtype=dtype).flatten(2).transpose(1, 2).expand(B, -1, -1)
        tol = 1e-4 if dtype == torch.float32 else 1e-10
        err = (uv - ref).abs().max().item()
        assert uv.shape == (B, 42, 2) and err < tol, f"round trip error {err} px"

    def test_gradcheck(self):
        X = (torch.rand(2, 4, 3, dtype=torch.float64) + torch.tensor([0, 0, 1.0], dtype=torch.float64))
        K = make_K(10, 12, 3, 4).expand(2, 3, 3)
        assert torch.autograd.gradcheck(lambda x: fmgeo.project_points(x, K), (X.requires_grad_(),))

    def test_zero_depth_is_finite(self):
        X = torch.zeros(1, 1, 3)
        assert torch.isfinite(fmgeo.project_points(X, make_K(1, 1, 0, 0, torch.float32))).all()

    def test_bad_input(self):
        K = make_K(10, 10, 2, 2)
        with pytest.raises(ValueError, match="X"):
            fmgeo.project_points(torch.zeros(1, 4, 2, dtype=torch.float64), K)
        with pytest.raises(ValueError, match="batch"):
            fmgeo.project_points(torch.ones(3, 4, 3, dtype=torch.float64), K.expand(2, 3, 3))


class TestUnprojectDepth:
    @pytest.mark.parametrize("B", [1, 2])
    def test_z_equals_depth(self, B):
        s = random_scene(3, B=B)
        X = fmgeo.unproject_depth(s.depth, s.K)
        assert X.shape == (B, 3, s.H, s.W)
        assert torch.allclose(X[:, 2:], s.depth), "the z component is not the depth"

    def test_bad_input(self):
        with pytest.raises(ValueError, match="depth"):
            fmgeo.unproject_depth(torch.ones(1, 2, 3, 3), make_K(1, 1, 0, 0, torch.float32))
        with pytest.raises(ValueError, match="K"):
            fmgeo.unproject_depth(torch.ones(1, 1, 3, 3), torch.zeros(1, 3, 3))


def test_kornia_agrees_at_zero_skew_and_drops_skew():
    """kornia's project_points / depth_to_3d_v2 equal fmgeo's at zero skew; with skew only fmgeo's is K X."""
    from kornia.geometry.camera import project_points as k_project
    from kornia.geometry.depth import depth_to_3d_v2

    dt = torch.float64
    K = torch.tensor([[[100.0, 0.0, 50.0], [0.0, 110.0, 40.0], [0.0, 0.0, 1.0]]], dtype=dt)
    X = torch.tensor([[[1.0, 2.0, 5.0], [-0.5, 0.3, 2.0]]], dtype=dt)
    d = torch.rand(1, 1, 4, 5, dtype=dt) + 1
    torch.testing.assert_close(fmgeo.project_points(X, K), k_project(X, K[:, None]), atol=1e-14, rtol=0)
    torch.testing.assert_close(fmgeo.unproject_depth(d, K), depth_to_3d_v2(d[:, 0], K).permute(0, 3, 1, 2),
                               atol=1e-14, rtol=0)
    Ks = K.clone()
    Ks[:, 0, 1] = 0.3
    x = X @ Ks.transpose(-2, -1)
    torch.testing.assert_close(fmgeo.project_points(X, Ks), x[..., :2] / x[..., 2:])
    assert not torch.allclose(k_project(X, Ks[:, None]), x[..., :2] / x[..., 2:])
