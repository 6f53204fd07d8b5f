"""fmnet.derotation (the turned-back target and flows carried through it) and ``FMD.predict(derotate=...)``."""

from __future__ import annotations

import math

import pytest
import torch

import fmgeo
from fmnet.derotation import derotate_images, derotation_homography, flow_through_homography
from fmnet.model import FMD
from tests.fmnet._pair import make_K, tiny_config


def _rotations(B, deg, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(B, 3, generator=g, dtype=dtype)
    return fmgeo.axis_angle_to_matrix(axis / axis.norm(dim=-1, keepdim=True) * math.radians(deg))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_homography_identity_and_inverse(dtype):
    K = make_K(2, 48, 64).to(dtype)
    eye = torch.eye(3, dtype=dtype).expand(2, 3, 3)
    assert torch.allclose(derotation_homography(K, eye), eye, atol=1e-6)
    R = _rotations(2, 8.0, dtype=dtype)
    M, M_back = derotation_homography(K, R), derotation_homography(K, R.transpose(-1, -2))
    assert M.dtype == dtype
    assert torch.allclose(M @ M_back, eye, atol=1e-5 if dtype == torch.float32 else 1e-12)


def test_flow_through_the_turn_is_the_rigid_flow_of_the_turned_pose():
    B, H, W = 2, 40, 56
    K = make_K(B, H, W).double()
    g = torch.Generator().manual_seed(1)
    depth = 2.0 + torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    R, t = _rotations(B, 6.0, seed=2), 0.1 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    flow = fmgeo.rigid_flow(depth, K, R, t)
    turned, front = flow_through_homography(flow, derotation_homography(K, R))
    expected = fmgeo.rigid_flow(depth, K, torch.eye(3, dtype=torch.float64).expand(B, 3, 3),
                                (R.transpose(-1, -2) @ t[..., None])[..., 0])
    assert bool(front.all()) and torch.allclose(turned, expected, atol=1e-9)
    back, _ = flow_through_homography(turned, torch.linalg.inv(derotation_homography(K, R)))
    assert torch.allclose(back, flow, atol=1e-9)


def test_behind_the_turned_camera_is_flagged_and_finite():
    K = make_K(1, 32, 32).double()
    M = derotation_homography(K, _rotations(1, 120.0, seed=3))
    g, front = flow_through_homography(torch.zeros(1, 2, 32, 32, dtype=torch.float64), M)
    assert not bool(front.all()) and bool(torch.isfinite(g).all())


def test_images_identity_and_border():
    img = torch.rand(2, 3, 32, 48, generator=torch.Generator().manual_seed(0))
    K = make_K(2, 32, 48)
    same, content = derotate_images(img, derotation_homography(K, torch.eye(3).expand(2, 3, 3)))
    assert torch.allclose(same, img, atol=1e-5) and bool(content.all()) and content.shape == (2, 1, 32, 48)
    turned, content = derotate_images(img, derotation_homography(K, _rotations(2, 10.0, dtype=torch.float32)))
    assert 0.2 < float(content.float().mean()) < 1.0 and turned.dtype == img.dtype
    assert bool(torch.isfinite(turned).all()) and float(turned.min()) >= 0 and float(turned.max()) <= 1


@pytest.fixture(scope="module")
def essential():
    import dataclasses

    torch.manual_seed(0)
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, flow=dataclasses.replace(cfg.flow, pose_solver="essential", pose_refine_steps=2))
    return FMD(cfg).eval()


def _inputs(B=1, N=2, H=64, W=64, seed=5):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, 3, H, W, generator=g), torch.rand(B, N, 3, H, W, generator=g), make_K(B, H, W)


def test_predict_zero_is_the_plain_predict(essential):
    S, T, K = _inputs()
    a, b = essential.predict(S, T, K), essential.predict(S, T, K, derotate=0)
    assert torch.equal(a.R, b.R) and torch.equal(a.t, b.t) and torch.equal(a.depth, b.depth)


def test_predict_composes_the_passes(essential):
    S, T, K = _inputs()
    B, N, C, H, W = T.shape
    r = essential.predict(S, T, K, derotate=1)
    r1 = essential.predict(S, T, K)
    M = derotation_homography(K[:, None].expand(B, N, 3, 3).reshape(-1, 3, 3), r1.R.double().reshape(-1, 3, 3))
    warped, _ = derotate_images(T.reshape(-1, C, H, W), M)
    r2 = essential.predict(S, warped.reshape(B, N, C, H, W), K)
    R1 = r1.R.double()
    assert torch.allclose(r.R.double(), R1 @ r2.R.double(), atol=1e-5)
    assert torch.allclose(r.t.double(), (R1 @ r2.t.double()[..., None])[..., 0], atol=1e-5)
    back, _ = flow_through_homography(r2.flows.reshape(-1, 2, H, W), torch.linalg.inv(M))
    assert torch.allclose(r.flows, back.reshape(B, N, 2, H, W).to(r.flows.dtype), atol=1e-4)
    assert torch.equal(r.depth, r2.depth) and r.T_tgt_src.shape == (B, N, 4, 4)
    assert torch.allclose(r.T_tgt_src[..., :3, :3], r.R) and bool(torch.isfinite(r.flows).all())


def test_predict_keeps_known_poses_exactly(essential):
    S, T, K = _inputs()
    R = _rotations(2, 5.0, seed=7, dtype=torch.float32)
    Tk = fmgeo.pose_from_rt(R, torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])).reshape(1, 2, 4, 4)
    known = torch.tensor([[True, False]])
    r = essential.predict(S, T, K, Tk, pose_known=known, derotate=2)
    assert torch.equal(r.R[0, 0], Tk[0, 0, :3, :3]) and torch.equal(r.t[0, 0], Tk[0, 0, :3, 3])
    assert bool(torch.isfinite(r.R).all()) and bool(torch.isfinite(r.depth).all())


def test_predict_batches_and_working_size(essential):
    S, T, K = _inputs(B=2, N=2, H=96, W=128, seed=9)
    old = essential.working_pixels
    essential.working_pixels = 64 * 48  # the passes run shrunk, the warps at the input size
    try:
        r = essential.predict(S, T, K, derotate=1)
    finally:
        essential.working_pixels = old
    assert r.R.shape == (2, 2, 3, 3) and r.flows.shape == (2, 2, 2, 96, 128) and r.depth.shape == (2, 1, 96, 128)
    assert bool(torch.isfinite(r.flows).all()) and bool(torch.isfinite(r.depth).all())
    eye = torch.eye(3).expand(2, 2, 3, 3)
    assert torch.allclose(r.R @ r.R.transpose(-1, -2), eye, atol=1e-4)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2"])
def test_predict_bad_derotate(essential, bad):
    S, T, K = _inputs(N=1)
    with pytest.raises(ValueError, match="derotate"):
        essential.predict(S, T, K, derotate=bad)
