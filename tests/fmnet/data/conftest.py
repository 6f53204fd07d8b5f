"""Fixtures of the fmnet.data tests: a small, fast generator configuration and shared helpers."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

import fmgeo
from fmnet.data import GeneratorConfig, SceneGenerator

SMALL = GeneratorConfig(size=(96, 80), num_views=3, num_textures=8, texture_size=64, shadow_map_size=256)


@pytest.fixture(scope="session")
def small_config() -> GeneratorConfig:
    return SMALL


@pytest.fixture(scope="session")
def small_generator() -> SceneGenerator:
    return SceneGenerator(SMALL)


def warp_to_source(targets: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Read each target (N, 3, H, W) at x + flow(x): the targets warped into the source frame."""
    n, _, h, w = targets.shape
    g = fmgeo.pixel_grid(h, w, dtype=targets.dtype) + flow
    g = torch.stack([2 * g[:, 0] / (w - 1) - 1, 2 * g[:, 1] / (h - 1) - 1], -1)
    return F.grid_sample(targets, g, mode="bilinear", padding_mode="border", align_corners=True)


def epipolar_distance(sample) -> torch.Tensor:
    """|distance| in px of x + flow(x) to the GT epipolar line, (N, H, W), float64."""
    T = sample["T_tgt_src"].double()
    R, t = fmgeo.rt_from_pose(T)
    n = R.shape[0]
    K = sample["K"].double()[None].expand(n, 3, 3)
    _, _, h, w = sample["flow"].shape
    lines = fmgeo.epipolar_lines(fmgeo.fundamental_from_pose(K, K, R, t), h, w)
    x = fmgeo.pixel_grid(h, w, dtype=torch.float64) + sample["flow"].double()
    return (lines[:, 0] * x[:, 0] + lines[:, 1] * x[:, 1] + lines[:, 2]).abs()
