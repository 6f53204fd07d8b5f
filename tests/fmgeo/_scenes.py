"""Random pinhole scenes (K, R, t, depth) for property tests, as hypothesis strategies and plain builders."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from hypothesis import strategies as st

import fmgeo

DT = torch.float64


@dataclass
class Scene:
    K: torch.Tensor  # (1, 3, 3)
    R: torch.Tensor  # (1, 3, 3)
    t: torch.Tensor  # (1, 3)
    r: torch.Tensor  # (1, 3) axis-angle of R
    depth: torch.Tensor  # (1, 1, H, W)

    @property
    def H(self) -> int:
        return self.depth.shape[-2]

    @property
    def W(self) -> int:
        return self.depth.shape[-1]


def make_K(fx: float, fy: float, cx: float, cy: float, dtype: torch.dtype = DT) -> torch.Tensor:
    return torch.tensor([[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]], dtype=dtype)


def make_scene(fx: float, aspect: float, cxr: float, cyr: float, r, t, dmin: float, seed: int,
               H: int = 12, W: int = 16, dtype: torch.dtype = DT) -> Scene:
    K = make_K(fx, fx * aspect, cxr * (W - 1), cyr * (H - 1), dtype)
    r_t = torch.tensor([r], dtype=dtype)
    t_t = torch.tensor([t], dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    depth = (dmin + 3 * dmin * torch.rand(1, 1, H, W, generator=g, dtype=dtype))
    return Scene(K, fmgeo.axis_angle_to_matrix(r_t), t_t, r_t, depth)


_unit = st.floats(-1.0, 1.0, allow_nan=False)
_rot = st.floats(-0.25, 0.25, allow_nan=False)


@st.composite
def scenes(draw, H: int = 12, W: int = 16, min_t: float = 0.1) -> Scene:
    """Random K (fx 8-40 px, aspect 0.8-1.25, principal point inside), R (|r_i| <= 0.25), t (norm >= min_t),
    depth in [dmin, 4 dmin] with dmin in [1, 5]."""
    fx = draw(st.floats(8.0, 40.0))
    aspect = draw(st.floats(0.8, 1.25))
    cxr = draw(st.floats(0.2, 0.8))
    cyr = draw(st.floats(0.2, 0.8))
    r = [draw(_rot) for _ in range(3)]
    t = [draw(_unit) for _ in range(3)]
    norm = sum(v * v for v in t) ** 0.5
    if norm < min_t:
        t = [min_t, 0.0, 0.0] if norm == 0 else [v * min_t / norm for v in t]
    dmin = draw(st.floats(1.0, 5.0))
    seed = draw(st.integers(0, 2**31 - 1))
    return make_scene(fx, aspect, cxr, cyr, r, t, dmin, seed, H, W)


def random_scene(seed: int = 0, B: int = 1, H: int = 12, W: int = 16, dtype: torch.dtype = DT) -> Scene:
    """A batch of B random scenes from a torch seed (for non-hypothesis tests)."""
    g = torch.Generator().manual_seed(seed)

    def u(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=dtype)

    fx = u(B, lo=10, hi=30)
    fy = fx * u(B, lo=0.9, hi=1.1)
    K = torch.zeros(B, 3, 3, dtype=dtype)
    K[:, 0, 0], K[:, 1, 1] = fx, fy
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = u(B, lo=0.3, hi=0.7) * (W - 1), u(B, lo=0.3, hi=0.7) * (H - 1), 1.0
    r = u(B, 3, lo=-0.2, hi=0.2)
    t = u(B, 3, lo=-1, hi=1)
    t = t / t.norm(dim=-1, keepdim=True)
    depth = u(B, 1, H, W, lo=2, hi=8)
    return Scene(K, fmgeo.axis_angle_to_matrix(r), t, r, depth)
