"""Tests for fmgeo.cost_volume: epipolar and window cost volumes (values, gradients, memory, bad input)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as nnf
from hypothesis import given, settings
from hypothesis import strategies as st

import fmgeo

from ._scenes import DT, make_K, random_scene, scenes

SETTINGS = settings(max_examples=15, deadline=None)


def _bilinear(f: torch.Tensor, u: float, v: float) -> torch.Tensor:
    """Bilinear read of f (C, H, W) at pixel (u, v); zeros outside (pure-Python reference)."""
    C, H, W = f.shape
    u0, v0 = math.floor(u), math.floor(v)
    out = torch.zeros(C, dtype=f.dtype)
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u0 + du, v0 + dv
            w = (1 - abs(u - uu)) * (1 - abs(v - vv))
            if 0 <= uu < W and 0 <= vv < H and w > 0:
                out = out + w * f[:, vv, uu]
    return out


def _reference(f_src, f_tgt, grid):
    """Brute-force loop over batch, samples and pixels."""
    B, D, H, W, _ = grid.shape
    out = torch.zeros(B, D, H, W, dtype=f_src.dtype)
    for b in range(B):
        for d in range(D):
            for y in range(H):
                for x in range(W):
                    u, v = grid[b, d, y, x].tolist()
                    out[b, d, y, x] = (f_src[b, :, y, x] * _bilinear(f_tgt[b], u, v)).mean()
    return out


def _dense_reference(f_src, f_tgt, grid):
    """Differentiable reference that materialises (B, C, D, H, W) (for gradient comparisons)."""
    B, D, H, W, _ = grid.shape
    g = fmgeo.normalize_pixels(grid, *f_tgt.shape[-2:]).reshape(B, D * H, W, 2)
    s = nnf.grid_sample(f_tgt, g, align_corners=True).view(B, -1, D, H, W)
    return (s * f_src.unsqueeze(2)).mean(1)


def _features(B, C, H, W, seed, dtype=DT, grad=False):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(B, C, H, W, generator=g, dtype=dtype).requires_grad_(grad)
    b = torch.randn(B, C, H, W, generator=g, dtype=dtype).requires_grad_(grad)
    return a, b


def _setup(seed=0, B=1, C=3, H=4, W=5, dtype=DT):
    s = random_scene(seed, B=B, H=H, W=W, dtype=dtype)
    flow = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t)
    flow = flow + torch.randn(flow.shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)
    f_src, f_tgt = _features(B, C, H, W, seed, dtype)
    return s, flow, f_src, f_tgt


class TestEpipolarCostVolume:
    @SETTINGS
    @given(scenes(H=4, W=5), st.integers(0, 2), st.integers(0, 2), st.integers(0, 1000))
    def test_equals_brute_force(self, s, h_max, v_max, seed):
        flow = fmgeo.rigid_flow(s.depth, s.K, s.R, s.t)
        flow = flow + torch.randn(flow.shape, generator=torch.Generator().manual_seed(seed), dtype=DT)
        f_src, f_tgt = _features(1, 3, 4, 5, seed)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        cv = fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, h_max, v_max)
        ref = _reference(f_src, f_tgt, fmgeo.epipolar_grid(flow, F, h_max, v_max))
        assert cv.shape == (1, (2 * h_max + 1) * (2 * v_max + 1), 4, 5)
        err = (cv - ref).abs().max().item()
        assert err < 1e-12, f"differs from the brute-force loop by {err}"

    @pytest.mark.parametrize("B", [1, 2])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_shape_dtype(self, B, dtype):
        s, flow, f_src, f_tgt = _setup(1, B=B, C=4, H=6, W=7, dtype=dtype)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        cv = fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 3, 1)
        assert cv.shape == (B, 21, 6, 7) and cv.dtype == dtype

    @pytest.mark.parametrize("chunk", [1, 4, 100])
    def test_chunk_invariant(self, chunk):
        s, flow, f_src, f_tgt = _setup(2, B=2, C=4, H=5, W=6)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        a = fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 2, 2, chunk=chunk)
        b = fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 2, 2, chunk=7)
        assert torch.allclose(a, b, atol=1e-14), f"chunk={chunk} changes the result by {(a - b).abs().max()}"

    def test_gradcheck_features_flow_pose(self):
        s, flow, f_src, f_tgt = _setup(3, B=2, C=2, H=3, W=4)
        args = (f_src.requires_grad_(), f_tgt.requires_grad_(), flow.requires_grad_(),
                s.r.clone().requires_grad_(), s.t.clone().requires_grad_())

        def fn(f_src, f_tgt, flow, r, t):
            F = fmgeo.fundamental_from_pose(s.K, s.K, fmgeo.axis_angle_to_matrix(r), t)
            return fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 1, 1, chunk=4)

        assert torch.autograd.gradcheck(fn, args)

    def test_gradient_matches_dense_reference(self):
        s, flow, f_src, f_tgt = _setup(4, B=2, C=8, H=8, W=9)
        f_src.requires_grad_(), f_tgt.requires_grad_(), flow.requires_grad_()
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        w = torch.randn(2, 45, 8, 9, dtype=DT)
        grads = torch.autograd.grad((fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 4, 2) * w).sum(),
                                    (f_src, f_tgt, flow))
        ref = _dense_reference(f_src, f_tgt, fmgeo.epipolar_grid(flow, F, 4, 2))
        grads_ref = torch.autograd.grad((ref * w).sum(), (f_src, f_tgt, flow))
        for name, a, b in zip(("f_src", "f_tgt", "flow"), grads, grads_ref):
            err = (a - b).abs().max().item()
            assert err < 1e-12, f"gradient w.r.t. {name} differs from the dense reference by {err}"

    @pytest.mark.parametrize("which", ["f_src", "f_tgt", "flow"])
    def test_gradient_of_one_input(self, which):
        s, flow, f_src, f_tgt = _setup(16, B=1, C=4, H=5, W=6)
        inputs = {"f_src": f_src, "f_tgt": f_tgt, "flow": flow}
        inputs[which].requires_grad_()
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        (g,) = torch.autograd.grad(fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 2, 1).sum(), inputs[which])
        (ref,) = torch.autograd.grad(_dense_reference(f_src, f_tgt, fmgeo.epipolar_grid(flow, F, 2, 1)).sum(),
                                     inputs[which])
        assert (g - ref).abs().max() < 1e-12, f"gradient w.r.t. {which} alone is off by {(g - ref).abs().max()}"

    def test_no_BCDHW_saved_for_backward(self):
        B, C, H, W = 1, 32, 10, 12
        s, flow, f_src, f_tgt = _setup(5, B=B, C=C, H=H, W=W)
        f_src.requires_grad_(), f_tgt.requires_grad_(), flow.requires_grad_()
        saved = {}

        def pack(x):  # count each tensor once (a tensor can be packed more than once)
            saved[(x.data_ptr(), tuple(x.shape))] = x.numel()
            return x

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda x: x):
            F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
            fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 4, 2)
        D = 45
        bound = 3 * B * C * H * W + 3 * B * D * H * W
        total = sum(saved.values())
        assert max(saved.values()) < B * C * D * H * W, f"a saved tensor has {max(saved.values())} elements"
        assert total <= bound, f"autograd saves {total} elements, more than 3 (B C H W + B D H W) = {bound}"

    @pytest.mark.slow  # the profiler start-up takes seconds; bench/cost_volume.py measures the same peak
    def test_peak_memory_bounded(self):
        # Peak of live torch CPU allocations over forward + backward (profiler allocation records) must stay
        # far below one (B, C, D, H, W) tensor.
        B, C, H, W, D = 1, 32, 16, 20, 45
        s, flow, f_src, f_tgt = _setup(15, B=B, C=C, H=H, W=W, dtype=torch.float32)
        f_src.requires_grad_(), f_tgt.requires_grad_(), flow.requires_grad_()
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], profile_memory=True) as prof:
            fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 4, 2).sum().backward()
        results = getattr(prof.profiler, "kineto_results", None)
        if results is None:
            pytest.skip("this torch profiler exposes no raw allocation records")
        recs = sorted((e for e in results.events() if e.name() == "[memory]"), key=lambda e: e.start_ns())
        cur = peak = 0
        for e in recs:
            cur += e.nbytes()
            peak = max(peak, cur)
        dense = B * C * D * H * W * 4
        linear = (B * C * H * W + B * D * H * W) * 4
        assert peak < dense / 2, f"peak {peak} B is not far below one (B,C,D,H,W) tensor ({dense} B)"
        assert peak < 12 * linear, f"peak {peak} B exceeds 12 x (BCHW + BDHW) = {12 * linear} B"

    def test_out_of_image_reads_zero(self):
        f_src, f_tgt = _features(1, 2, 3, 4, 6)
        flow = torch.full((1, 2, 3, 4), 100.0, dtype=DT)
        F = fmgeo.fundamental_from_pose(make_K(5, 5, 1.5, 1), make_K(5, 5, 1.5, 1), torch.eye(3, dtype=DT)[None],
                                        torch.tensor([[1.0, 0.0, 0.0]], dtype=DT))
        assert torch.equal(fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 1, 1), torch.zeros(1, 9, 3, 4,
                                                                                                 dtype=DT))

    def test_zero_translation_finite(self):
        s, flow, f_src, f_tgt = _setup(7, C=2, H=4, W=5)
        f_src.requires_grad_(), flow.requires_grad_()
        t = torch.zeros(1, 3, dtype=DT, requires_grad=True)
        cv = fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, fmgeo.fundamental_from_pose(s.K, s.K, s.R, t), 2, 1)
        cv.sum().backward()
        assert torch.isfinite(cv).all() and torch.isfinite(flow.grad).all() and torch.isfinite(t.grad).all()
        win = fmgeo.window_cost_volume(f_src, f_tgt, fmgeo.regularize_flow(flow, torch.zeros(1, 3, 3,
                                                                                             dtype=DT)), 2)
        # The axis fallback makes the degenerate epipolar grid a (transposed) sub-window of the square window.
        sub = win.view(1, 5, 5, 4, 5)[:, 1:4, :].permute(0, 2, 1, 3, 4).reshape(1, 15, 4, 5)
        assert torch.allclose(cv, sub), "with t = 0 the grid should fall back to the axis-aligned window"

    def test_bad_input(self):
        s, flow, f_src, f_tgt = _setup(8, C=2, H=4, W=5)
        F = fmgeo.fundamental_from_pose(s.K, s.K, s.R, s.t)
        with pytest.raises(ValueError, match="channels"):
            fmgeo.epipolar_cost_volume(f_src, f_tgt[:, :1], flow, F, 1, 1)
        with pytest.raises(ValueError, match="batch"):
            fmgeo.epipolar_cost_volume(f_src, f_tgt.expand(2, -1, -1, -1), flow, F, 1, 1)
        with pytest.raises(ValueError, match="flow"):
            fmgeo.epipolar_cost_volume(f_src, f_tgt, flow[..., :3], F, 1, 1)
        with pytest.raises(ValueError, match="dtype"):
            fmgeo.epipolar_cost_volume(f_src, f_tgt.float(), flow, F, 1, 1)
        with pytest.raises(ValueError, match="f_src.*non-finite"):
            fmgeo.epipolar_cost_volume(f_src / 0, f_tgt, flow, F, 1, 1)
        with pytest.raises(ValueError, match="chunk"):
            fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 1, 1, chunk=0)


class TestWindowCostVolume:
    @pytest.mark.parametrize("radius", [0, 1, 2])
    def test_integer_shifts(self, radius):
        # With zero flow the window samples integer shifts: compare with explicit shifted dot products.
        f_src, f_tgt = _features(2, 3, 5, 6, 9)
        cv = fmgeo.window_cost_volume(f_src, f_tgt, torch.zeros(2, 2, 5, 6, dtype=DT), radius)
        pad = nnf.pad(f_tgt, (radius,) * 4)
        n = 2 * radius + 1
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                shifted = pad[:, :, radius + dy:radius + dy + 5, radius + dx:radius + dx + 6]
                ref = (f_src * shifted).mean(1)
                k = (dy + radius) * n + (dx + radius)
                err = (cv[:, k] - ref).abs().max().item()
                assert err < 1e-12, f"sample k={k} (dx={dx}, dy={dy}) is off by {err}"

    def test_equals_brute_force_fractional(self):
        f_src, f_tgt = _features(1, 3, 4, 5, 10)
        flow = torch.randn(1, 2, 4, 5, dtype=DT, generator=torch.Generator().manual_seed(1)) * 2
        cv = fmgeo.window_cost_volume(f_src, f_tgt, flow, 1)
        ref = _reference(f_src, f_tgt, fmgeo.window_grid(flow, 1))
        assert (cv - ref).abs().max() < 1e-12, f"differs from the loop by {(cv - ref).abs().max()}"

    @pytest.mark.parametrize("B", [1, 3])
    def test_shape(self, B):
        f_src, f_tgt = _features(B, 4, 6, 7, 11, dtype=torch.float32)
        assert fmgeo.window_cost_volume(f_src, f_tgt, torch.zeros(B, 2, 6, 7), 4).shape == (B, 81, 6, 7)

    def test_gradcheck(self):
        f_src, f_tgt = _features(2, 2, 3, 4, 12, grad=True)
        flow = (torch.randn(2, 2, 3, 4, dtype=DT, generator=torch.Generator().manual_seed(2)) * 1.5)
        assert torch.autograd.gradcheck(lambda a, b, w: fmgeo.window_cost_volume(a, b, w, 1, chunk=2),
                                        (f_src, f_tgt, flow.requires_grad_()))

    def test_bad_input(self):
        f_src, f_tgt = _features(1, 2, 3, 4, 13)
        with pytest.raises(ValueError, match="radius"):
            fmgeo.window_cost_volume(f_src, f_tgt, torch.zeros(1, 2, 3, 4, dtype=DT), -1)
        with pytest.raises(ValueError, match="flow"):
            fmgeo.window_cost_volume(f_src, f_tgt, torch.zeros(1, 2, 4, 4, dtype=DT), 1)
        with pytest.raises(ValueError, match="f_tgt"):
            fmgeo.window_cost_volume(f_src, f_tgt[0], torch.zeros(1, 2, 3, 4, dtype=DT), 1)


class TestDefaultChunk:
    @pytest.mark.parametrize("D,C,expect", [(45, 96, 1), (81, 16, 5), (21, 32, 1), (81, 1, 81)])
    def test_values(self, D, C, expect):
        k = fmgeo.default_chunk(D, C)
        assert k == expect and k * C <= max(C, D), f"default_chunk({D}, {C}) = {k}"


class TestWindowGrid:
    def test_offsets(self):
        flow = torch.full((1, 2, 2, 3), 0.5, dtype=DT)
        g = fmgeo.window_grid(flow, 1)
        assert g.shape == (1, 9, 2, 3, 2)
        assert g[0, :, 1, 2].tolist() == [[2.5 + dx, 1.5 + dy] for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


class TestCostVolumeFromGrid:
    def test_grid_shape_checked(self):
        f_src, f_tgt = _features(1, 2, 3, 4, 14)
        with pytest.raises(ValueError, match="grid"):
            fmgeo.cost_volume_from_grid(f_src, f_tgt, torch.zeros(1, 5, 3, 3, 2, dtype=DT))

    def test_different_target_size(self):
        f_src = torch.randn(1, 2, 3, 4, dtype=DT)
        f_tgt = torch.randn(1, 2, 6, 8, dtype=DT)
        grid = torch.rand(1, 3, 3, 4, 2, dtype=DT) * torch.tensor([7.0, 5.0], dtype=DT)
        out = fmgeo.cost_volume_from_grid(f_src, f_tgt, grid)
        assert (out - _reference(f_src, f_tgt, grid)).abs().max() < 1e-12
