"""fmgeo under torch.autocast (CPU bfloat16): geometry in float32 / float64, features in the compute dtype,
documented output dtypes; outside autocast mixed dtypes still raise the ValueError naming the arguments."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as nnf

import fmgeo

BF16 = torch.bfloat16


def _scene(dtype=torch.float32, B=2, H=12, W=16, C=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[20.0, 0.0, (W - 1) / 2], [0.0, 20.0, (H - 1) / 2], [0.0, 0.0, 1.0]]).expand(B, 3, 3)
    r = 0.05 * torch.randn(B, 3, generator=g)
    t = nnf.normalize(torch.randn(B, 3, generator=g) + torch.tensor([1.0, 0.0, 0.0]), dim=1)
    f_src = torch.randn(B, C, H, W, generator=g)
    f_tgt = torch.randn(B, C, H, W, generator=g)
    flow = 2 * torch.randn(B, 2, H, W, generator=g)
    depth = 2 + torch.rand(B, 1, H, W, generator=g)
    return {k: v.to(dtype).contiguous() for k, v in dict(K=K, r=r, t=t, f_src=f_src, f_tgt=f_tgt, flow=flow,
                                                          depth=depth).items()}


def _autocast():
    return torch.autocast("cpu", dtype=BF16)


class TestGeometryUnderAutocast:
    def test_mixed_inputs_run_in_float32(self):
        s = _scene()
        R = fmgeo.axis_angle_to_matrix(s["r"])
        ref = fmgeo.fundamental_from_pose(s["K"], s["K"], R, s["t"])
        with _autocast():
            K_l = fmgeo.scale_intrinsics(s["K"], 0.5, 0.5)  # S @ K would be bf16 under autocast
            F = fmgeo.fundamental_from_pose(s["K"].to(BF16), s["K"], R, s["t"].to(BF16))
            w_r = fmgeo.regularize_flow(s["flow"].to(BF16), ref)
            tri = fmgeo.triangulation_layer(s["flow"].to(BF16), s["K"], R.to(BF16), s["t"])
            flow = fmgeo.rigid_flow(s["depth"].to(BF16), s["K"], R, s["t"])
            R_ac = fmgeo.axis_angle_to_matrix(s["r"])
        for name, x in dict(K_l=K_l, F=F, w_r=w_r, tri=tri, flow=flow, R=R_ac).items():
            assert x.dtype == torch.float32, f"{name}: {x.dtype}"
        # F from bf16-rounded K and t: close to the float32 one, and R is exactly the float32 one
        assert torch.allclose(F / F.norm(dim=(1, 2), keepdim=True), ref / ref.norm(dim=(1, 2), keepdim=True),
                              atol=2e-2)
        assert torch.equal(R_ac, R)
        assert torch.allclose(K_l, fmgeo.scale_intrinsics(s["K"], 0.5, 0.5))

    def test_float64_stays_float64(self):
        s = _scene(torch.float64)
        R = fmgeo.axis_angle_to_matrix(s["r"])
        with _autocast():
            F = fmgeo.fundamental_from_pose(s["K"], s["K"], R, s["t"].float())
            d, valid = fmgeo.triangulate_depth(s["flow"], s["K"], R, s["t"])
        assert F.dtype == torch.float64 and d.dtype == torch.float64 and valid.dtype == torch.bool

    def test_mixed_dtypes_outside_autocast_still_raise(self):
        s = _scene()
        R = fmgeo.axis_angle_to_matrix(s["r"])
        with pytest.raises(ValueError, match=r"same dtype \(K_src: torch.bfloat16, K_tgt: torch.float32"):
            fmgeo.fundamental_from_pose(s["K"].to(BF16), s["K"], R, s["t"])
        with pytest.raises(ValueError, match="flow: torch.bfloat16"):
            fmgeo.triangulation_layer(s["flow"].to(BF16), s["K"], R, s["t"])
        with pytest.raises(ValueError, match="f_src and f_tgt must have the same dtype"):
            fmgeo.window_cost_volume(s["f_src"].to(BF16), s["f_tgt"], s["flow"], 1)

    def test_losses_and_metrics_in_float32(self):
        s = _scene()
        with _autocast():
            b = s["flow"].to(BF16)[:, None]
            loss = fmgeo.flow_loss([b], b.float())
            m = fmgeo.depth_metrics(s["depth"].to(BF16), s["depth"])
        assert loss.dtype == torch.float32 and float(loss) == 0.0
        assert all(v.dtype == torch.float32 for v in m.values() if isinstance(v, torch.Tensor))


class TestCostVolumesUnderAutocast:
    @pytest.mark.parametrize("kind", ["epipolar", "window"])
    def test_dtype_values_and_gradients(self, kind):
        s = _scene()
        R = fmgeo.axis_angle_to_matrix(s["r"])
        F = fmgeo.fundamental_from_pose(s["K"], s["K"], R, s["t"])

        def volume(fs, ft, flow):
            if kind == "epipolar":
                return fmgeo.epipolar_cost_volume(fs, ft, flow, F, 2, 1)
            return fmgeo.window_cost_volume(fs, ft, flow, 1)

        ref = volume(s["f_src"], s["f_tgt"], s["flow"])
        fs = s["f_src"].to(BF16).requires_grad_()
        ft = s["f_tgt"].to(BF16).requires_grad_()
        flow = s["flow"].clone().requires_grad_()
        with _autocast():
            cost = volume(fs, ft, flow)
        assert cost.dtype == BF16  # costs in the compute dtype
        # only the bf16 rounding of the features and of the costs: positions are float32
        fs32, ft32 = fs.detach().float(), ft.detach().float()
        exact = volume(fs32, ft32, s["flow"])
        assert (cost.float() - exact).abs().max() < 2e-2 * exact.abs().max()
        assert (cost.float() - ref).abs().max() < 5e-2 * ref.abs().max()
        cost.float().square().sum().backward()
        for name, x in (("f_src", fs), ("f_tgt", ft), ("flow", flow)):
            assert x.grad is not None and x.grad.dtype == x.dtype and bool(torch.isfinite(x.grad).all()), name
        assert float(flow.grad.abs().sum()) > 0

    def test_normalize_features_matches_torch(self):
        f = torch.randn(2, 8, 5, 6, dtype=torch.float64, requires_grad=True)
        assert torch.allclose(fmgeo.normalize_features(f), nnf.normalize(f, dim=1, eps=1e-6), atol=1e-14)
        assert torch.autograd.gradcheck(lambda x: fmgeo.normalize_features(x, scale=2.0), (f,))
        z = torch.zeros(1, 4, 2, 2, requires_grad=True)
        out = fmgeo.normalize_features(z)
        out.sum().backward()
        assert float(out.detach().abs().max()) == 0.0 and bool(torch.isfinite(z.grad).all())
        assert fmgeo.normalize_features(f.detach().to(BF16)).dtype == BF16


def test_pose_from_flow_under_autocast_is_the_float32_solve():
    # a bf16 flow (as the estimators produce under autocast): the solve runs in float64 with autocast off and
    # returns float32, equal to the float32 solve of the same (bf16-rounded) flow; gradients reach flow and weights
    g = torch.Generator().manual_seed(5)
    H, W = 24, 32
    K = torch.tensor([[[28.0, 0, 15.5], [0, 28.0, 11.5], [0, 0, 1]]])
    depth = 2 + torch.rand(1, 1, H, W, generator=g)
    R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.02, -0.01, 0.03]]))
    t = torch.tensor([[0.3, 0.05, 0.1]])
    flow = fmgeo.rigid_flow(depth, K, R, t).to(BF16).requires_grad_()
    w = torch.rand(1, 1, H, W, generator=g).requires_grad_()
    with _autocast():
        R1, t1 = fmgeo.pose_from_flow(flow, K, w, 3, 0.5, refine_steps=4, stride=2)
    assert R1.dtype == torch.float32 and t1.dtype == torch.float32
    R0, t0 = fmgeo.pose_from_flow(flow.detach().float(), K, w.detach(), 3, 0.5, refine_steps=4, stride=2)
    assert torch.allclose(R1, R0, atol=1e-6) and torch.allclose(t1, t0, atol=1e-6)
    (R1.sum() + t1.sum()).backward()
    assert torch.isfinite(flow.grad.float()).all() and torch.isfinite(w.grad).all() and bool(w.grad.abs().sum() > 0)
