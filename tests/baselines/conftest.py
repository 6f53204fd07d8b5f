"""Fixtures of the baseline tests: rendered textured scenes with exact depth and poses (rendered once)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.baselines._scenes import make_sequence


@pytest.fixture(scope="session")
def room():
    """320x256 source + two targets with moderate motion (0.36 m / 0.40 m baselines, 2.6 / 3.4 deg)."""
    return make_sequence(320, 256)


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 -> ``(3, H, W)`` float32 in [0, 1]."""
    return torch.from_numpy(img).permute(2, 0, 1).float() / 255.0


def textureless(height: int = 256, width: int = 320) -> np.ndarray:
    """A smooth horizontal gradient: no corners, no SIFT keypoints worth matching."""
    ramp = np.linspace(60, 200, width, dtype=np.float32)[None, :, None]
    return np.broadcast_to(ramp, (height, width, 3)).astype(np.uint8).copy()
