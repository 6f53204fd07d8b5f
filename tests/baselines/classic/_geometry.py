"""Synthetic correspondences with known geometry for the classic-pipeline unit tests."""

from __future__ import annotations

import torch

import fmgeo


def make_K(dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([[300.0, 0.0, 159.5], [0.0, 300.0, 127.5], [0.0, 0.0, 1.0]], dtype=dtype)


def make_motion(seed: int = 0, dtype=torch.float64):
    """A moderate random motion ``T_tgt_src``: rotation up to ~6 deg, unit translation."""
    g = torch.Generator().manual_seed(seed)
    r = (torch.rand(3, generator=g, dtype=dtype) - 0.5) * 0.2
    t = torch.rand(3, generator=g, dtype=dtype) - 0.5
    t[0] += 1.0
    return fmgeo.axis_angle_to_matrix(r), t / t.norm()


def make_matches(n: int = 200, seed: int = 0, noise: float = 0.0, dtype=torch.float64):
    """Points 2-8 units in front of the source seen in both views: ``(pts_src, pts_tgt, X, K, R, t)``."""
    g = torch.Generator().manual_seed(seed + 100)
    K = make_K(dtype)
    R, t = make_motion(seed, dtype)
    uv = torch.rand(n, 2, generator=g, dtype=dtype) * torch.tensor([320.0, 256.0], dtype=dtype)
    z = 2.0 + 6.0 * torch.rand(n, generator=g, dtype=dtype)
    X = torch.cat([uv, torch.ones(n, 1, dtype=dtype)], 1) @ torch.linalg.inv(K).T * z[:, None]
    pts_src = fmgeo.project_points(X[None], K[None])[0]
    pts_tgt = fmgeo.project_points((X @ R.T + t)[None], K[None])[0]
    if noise > 0:
        pts_src = pts_src + noise * torch.randn(pts_src.shape, generator=g, dtype=dtype)
        pts_tgt = pts_tgt + noise * torch.randn(pts_tgt.shape, generator=g, dtype=dtype)
    return pts_src, pts_tgt, X, K, R, t
