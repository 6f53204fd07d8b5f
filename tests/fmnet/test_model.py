"""Tests of fmnet.model: FMD.forward / predict shapes, gradients from the full loss, determinism, known poses and
metric scale, the tri ablation, stages, bad inputs, and fmnet.load."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import fmgeo
import fmnet
from fmnet.blocks import upsample_flow
from fmnet.model import DEFAULT_WEIGHTS, FMD, FMDResult
from tests.fmnet._pair import make_K, render_pair, tiny_config


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return FMD(tiny_config()).eval()


@pytest.fixture(scope="module")
def pair():
    return render_pair(64, 64, num_targets=2)


def _rand(B, N, H, W, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, 3, H, W, generator=g), torch.rand(B, N, 3, H, W, generator=g), make_K(B, H, W)


def _full_loss(out, p):
    N = p.targets.shape[1]
    R_gt, t_gt = p.T_tgt_src[..., :3, :3], p.T_tgt_src[..., :3, 3]
    r_gt = fmgeo.matrix_to_axis_angle(R_gt.reshape(-1, 3, 3)).reshape(1, N, 3)
    return (fmgeo.flow_loss(out["flows"], p.flow, p.flow_valid)
            + fmgeo.motion_loss(out["rotations"], out["translations"], r_gt, t_gt)
            + fmgeo.scale_invariant_depth_loss(out["log_depths"], p.depth)
            + fmgeo.depth_gradient_loss(out["log_depths"], p.depth))


class TestForward:
    @pytest.mark.parametrize("B,N", [(1, 1), (2, 2)])
    def test_keys_and_shapes(self, model, B, N):
        H, W = 64, 96
        out = model(*_rand(B, N, H, W))
        assert set(out) == {"flows", "rotations", "translations", "R", "t", "log_depths", "depth"}
        assert [tuple(f.shape) for f in out["flows"]] == [(B, N, 2, H >> lv, W >> lv) for lv in range(5, 0, -1)]
        assert [tuple(r.shape) for r in out["rotations"]] == [(B, N, 3)] * 3
        assert [tuple(ld.shape) for ld in out["log_depths"]] == [(B, 1, H >> lv, W >> lv) for lv in (3, 2, 1)]
        assert out["depth"].shape == (B, 1, H, W)
        assert bool((out["depth"] > 0).all()) and bool(torch.isfinite(out["depth"]).all())

    def test_every_parameter_gets_gradient(self, pair):
        torch.manual_seed(0)
        m = FMD(tiny_config()).train()
        _full_loss(m(pair.source, pair.targets, pair.K), pair).backward()
        missing = [n for n, q in m.named_parameters() if q.grad is None or not bool(q.grad.abs().sum() > 0)]
        assert not missing, f"{len(missing)} parameters got no gradient, e.g. {missing[:5]}"
        bad = [n for n, q in m.named_parameters() if not bool(torch.isfinite(q.grad).all())]
        assert not bad, f"non-finite gradients in {bad[:5]}"

    def test_stage_flow_and_depth(self, pair):
        torch.manual_seed(0)
        m = FMD(tiny_config())
        out = m(pair.source, pair.targets, pair.K, stage="flow")
        assert "depth" not in out and "log_depths" not in out and len(out["flows"]) == 5
        out = m(pair.source, pair.targets, pair.K, stage="depth")
        fmgeo.scale_invariant_depth_loss(out["log_depths"], pair.depth).backward()
        assert all(q.grad is None for q in m.flow_motion.parameters()), "stage='depth' must freeze flow-motion"
        assert all(q.grad is not None for q in m.depth_net.parameters())
        with pytest.raises(ValueError, match="stage"):
            m(pair.source, pair.targets, pair.K, stage="pose")

    def test_eval_determinism(self, model, pair):
        a = model(pair.source, pair.targets, pair.K)
        b = model(pair.source, pair.targets, pair.K)
        for k in ("depth", "R", "t"):
            assert torch.equal(a[k], b[k]), f"{k} differs between two eval calls"

    def test_tri_ablation(self, monkeypatch, pair):
        calls = {"layer": 0, "direct": 0}
        layer, direct = fmgeo.triangulation_layer, fmgeo.triangulate_depth

        def spy_layer(*a):
            calls["layer"] += 1
            return layer(*a)

        def spy_direct(*a, **k):
            calls["direct"] += 1
            return direct(*a, **k)

        monkeypatch.setattr(fmgeo, "triangulation_layer", spy_layer)
        monkeypatch.setattr(fmgeo, "triangulate_depth", spy_direct)
        on, off = FMD(tiny_config()), FMD(tiny_config(tri=False))
        assert on.depth_net.in_channels - off.depth_net.in_channels == 7
        on(pair.source, pair.targets, pair.K)
        assert calls == {"layer": 1, "direct": 0}
        out = off(pair.source, pair.targets, pair.K)
        assert calls == {"layer": 1, "direct": 1} and out["depth"].shape == (1, 1, 64, 64)

    def test_float64(self, pair):
        m = FMD(tiny_config()).double()
        out = m(pair.source.double(), pair.targets.double(), pair.K.double())
        assert out["depth"].dtype == torch.float64 and torch.isfinite(out["depth"]).all()


class TestKnownPoses:
    def test_substitution_and_metric_scale(self, model, pair):
        base = model(pair.source, pair.targets, pair.K)
        T = pair.T_tgt_src
        out = model(pair.source, pair.targets, pair.K, T_tgt_src=T)
        assert torch.allclose(out["R"], T[..., :3, :3]) and torch.allclose(out["t"], T[..., :3, 3])
        d = (out["depth"] - base["depth"]).abs().max().item()
        assert d > 1e-6, "known poses must change the depth (they feed the triangulation layer)"
        # Depth scales with |t| of the first valid target: metric poses give metric depth.
        T3 = T.clone()
        T3[..., :3, 3] *= 3.0
        out3 = model(pair.source, pair.targets, pair.K, T_tgt_src=T3)
        ratio = out3["depth"] / out["depth"]
        assert (ratio - 3.0).abs().max().item() < 1e-3, f"depth ratio {ratio.min().item()}..{ratio.max().item()}"
        expect = torch.log(torch.tensor(3.0))
        for a, b in zip(out3["log_depths"], out["log_depths"]):
            assert ((a - b) - expect).abs().max().item() < 1e-4

    def test_partial_known(self, model, pair):
        T = pair.T_tgt_src
        known = torch.tensor([[False, True]])
        out = model(pair.source, pair.targets, pair.K, T_tgt_src=T, pose_known=known)
        assert torch.allclose(out["R"][0, 1], T[0, 1, :3, :3])
        own = fmgeo.axis_angle_to_matrix(out["rotations"][-1][0, 0])
        assert torch.allclose(out["R"][0, 0], own, atol=1e-6)
        # The network's own outputs are still returned for the loss.
        assert len(out["rotations"]) == 3 and not torch.allclose(out["rotations"][-1][0, 1],
                                                                 fmgeo.matrix_to_axis_angle(T[0, 1:, :3, :3])[0])

    def test_unknown_entries_are_ignored(self, model, pair):
        T = pair.T_tgt_src.clone()
        T[0, 0] = float("nan")
        known = torch.tensor([[False, True]])
        a = model(pair.source, pair.targets, pair.K, T_tgt_src=T, pose_known=known)
        b = model(pair.source, pair.targets, pair.K, T_tgt_src=pair.T_tgt_src, pose_known=known)
        assert torch.equal(a["depth"], b["depth"]) and bool(torch.isfinite(a["depth"]).all())

    def test_view_mask_ignores_invalid_views(self, model, pair):
        two = model(pair.source, pair.targets, pair.K)
        junk = torch.cat([pair.targets, torch.rand(1, 1, 3, 64, 64)], dim=1)
        three = model(pair.source, junk, pair.K, view_mask=torch.tensor([[True, True, False]]))
        err = (three["depth"] - two["depth"]).abs().max().item()
        assert err < 1e-5, f"a masked-out view changed the depth by {err}"
        first_invalid = model(pair.source, junk[:, [2, 0, 1]], pair.K, view_mask=torch.tensor([[False, True, True]]))
        err = (first_invalid["depth"] - two["depth"]).abs().max().item()
        assert err < 1e-5, f"mask of the first view: depth differs by {err}"


class TestPredict:
    @pytest.mark.parametrize("N", [1, 2, 3, 4, 5, 6])
    def test_shapes_odd_size(self, model, N):
        H, W = 94, 122  # padded to 96x128 inside predict (by 2 and 6 pixels, as 190x250 was to 192x256)
        res = model.predict(*_rand(1, N, H, W, seed=N))
        assert isinstance(res, FMDResult)
        assert res.depth.shape == (1, 1, H, W) and res.flows.shape == (1, N, 2, H, W)
        assert res.R.shape == (1, N, 3, 3) and res.t.shape == (1, N, 3) and res.T_tgt_src.shape == (1, N, 4, 4)
        assert torch.allclose(res.T_tgt_src[..., :3, :3], res.R) and torch.allclose(res.T_tgt_src[..., :3, 3], res.t)
        assert bool(torch.isfinite(res.depth).all()) and bool((res.depth > 0).all())

    def test_batch_of_two(self, model):
        res = model.predict(*_rand(2, 2, 40, 70))
        assert res.depth.shape == (2, 1, 40, 70) and res.flows.shape == (2, 2, 2, 40, 70)

    def test_matches_forward_on_multiple_of_32(self, model, pair):
        res = model.predict(pair.source, pair.targets, pair.K, depth_scale="network", precision="fp32")
        with torch.no_grad():  # the inference forms of the blocks (fmnet.blocks), as predict runs them
            out = model(pair.source, pair.targets, pair.K)
        assert torch.allclose(res.depth, out["depth"]) and torch.allclose(res.R, out["R"])
        scaled = model.predict(pair.source, pair.targets, pair.K, precision="fp32")  # the triangulation's scale
        ratio = scaled.depth / res.depth
        assert torch.allclose(ratio, ratio.flatten()[0].expand_as(ratio), rtol=1e-4)
        up = upsample_flow(out["flows"][-1][0])[None]
        assert torch.allclose(res.flows, up, atol=1e-5), "predict's flow is not the upsampled level-1 flow"

    def test_restores_training_mode_and_no_grad(self, pair):
        m = FMD(tiny_config()).train()
        for precision in ("fp32", "bf16", None):  # None: the default ("auto")
            res = m.predict(pair.source, pair.targets, pair.K, precision=precision)
            assert m.training and not res.depth.requires_grad and not res.R.requires_grad, precision


class TestWorkingSize:
    """``predict`` runs the networks at about ``working_pixels`` pixels for larger inputs, the outputs at the
    input size."""

    @staticmethod
    def _spy(model, monkeypatch):
        sizes = []
        forward = model._forward

        def spy(source, *args, **kwargs):
            sizes.append(tuple(source.shape[-2:]))
            return forward(source, *args, **kwargs)

        monkeypatch.setattr(model, "_forward", spy)
        return sizes

    def test_auto_shrinks_larger_inputs_and_brings_the_outputs_back(self, model, monkeypatch):
        import torch.nn.functional as F

        m = model
        monkeypatch.setattr(m, "working_pixels", 64 * 64)
        sizes = self._spy(m, monkeypatch)
        S, T, K = _rand(1, 1, 64, 128, seed=3)  # 2x the pixels: 128x64 -> 96x32 (the aspect, multiples of 32)
        res = m.predict(S, T, K)
        assert sizes == [(32, 96)]
        assert res.depth.shape == (1, 1, 64, 128) and res.flows.shape == (1, 1, 2, 64, 128)
        assert res.valid.shape == (1, 1, 64, 128) and res.valid.dtype == torch.bool
        small = m.predict(F.interpolate(S, size=(32, 96), mode="bilinear", antialias=True).clamp(0, 1),
                          F.interpolate(T[0], size=(32, 96), mode="bilinear", antialias=True).clamp(0, 1)[None],
                          fmgeo.scale_intrinsics(K, 0.75, 0.5), working_size=None)
        torch.testing.assert_close(res.R, small.R)
        torch.testing.assert_close(res.t, small.t)
        up = F.interpolate(small.flows[0], size=(64, 128), mode="bilinear", align_corners=False)
        torch.testing.assert_close(res.flows[0, :, 0], up[:, 0] / 0.75)  # in pixels of the input
        torch.testing.assert_close(res.flows[0, :, 1], up[:, 1] / 0.5)
        torch.testing.assert_close(res.depth, F.interpolate(small.depth, size=(64, 128), mode="bilinear"))

    def test_none_and_small_inputs_run_at_the_input_size(self, model, monkeypatch):
        m = model
        monkeypatch.setattr(m, "working_pixels", 64 * 64)
        sizes = self._spy(m, monkeypatch)
        m.predict(*_rand(1, 1, 64, 128), working_size=None)
        a = m.predict(*_rand(1, 1, 64, 64))  # not more than working_pixels: unchanged
        b = m.predict(*_rand(1, 1, 64, 64), working_size=None)
        monkeypatch.setattr(m, "working_pixels", None)
        m.predict(*_rand(1, 1, 64, 128))
        assert sizes == [(64, 128), (64, 64), (64, 64), (64, 128)]
        assert torch.equal(a.depth, b.depth) and torch.equal(a.flows, b.flows)

    def test_explicit_size(self, model, monkeypatch):
        sizes = self._spy(model, monkeypatch)
        res = model.predict(*_rand(1, 1, 40, 70), working_size=(96, 64))
        assert sizes == [(64, 96)] and res.depth.shape == (1, 1, 40, 70)

    @pytest.mark.parametrize("bad", ["big", (64,), (64, 16), (64.5, 64), "64x64", 64])
    def test_bad_working_size(self, model, bad):
        with pytest.raises(ValueError, match="working_size"):
            model.predict(*_rand(1, 1, 64, 64), working_size=bad)

    def test_loaded_default(self):
        assert FMD(tiny_config()).working_pixels == fmnet.model.WORKING_PIXELS == 320 * 256


_S, _T, _K = torch.rand(1, 3, 64, 64), torch.rand(1, 2, 3, 64, 64), make_K(1, 64, 64)


class TestMotionPrior:
    """``predict(motion_prior="forward")``: the coarsest pose head starts from forward motion."""

    @pytest.fixture(scope="class")
    def essential(self):
        torch.manual_seed(0)
        cfg = tiny_config()
        cfg = dataclasses.replace(cfg, flow=dataclasses.replace(cfg.flow, pose_solver="essential",
                                                                pose_refine_steps=2))
        return FMD(cfg).eval()

    def test_only_the_coarsest_head_starts_from_the_prior(self, essential, monkeypatch):
        from fmnet.pose_solver import EssentialPoseHead

        inits = []
        orig = EssentialPoseHead.forward

        def spy(self, features, flow, K, init=None):
            inits.append(None if init is None else (init[0].clone(), init[1].clone()))
            return orig(self, features, flow, K, init)

        monkeypatch.setattr(EssentialPoseHead, "forward", spy)
        S, T, K = _rand(1, 2, 64, 64, seed=4)
        a = essential.predict(S, T, K)
        assert inits == [None, None, None]
        inits.clear()
        b = essential.predict(S, T, K, motion_prior="forward")
        assert len(inits) == 3 and inits[1] is None and inits[2] is None
        R0, t0 = inits[0]
        assert torch.equal(R0, torch.eye(3).expand(2, 3, 3)) and torch.equal(t0, torch.tensor([[0.0, 0, -1]] * 2))
        assert b.R.shape == a.R.shape and torch.isfinite(b.depth).all()
        assert not torch.equal(a.t, b.t)  # the start changed the answer of this random network

    def test_bad_prior_and_the_regression_head(self, essential, model):
        S, T, K = _rand(1, 1, 64, 64)
        with pytest.raises(ValueError, match="motion_prior"):
            essential.predict(S, T, K, motion_prior="backward")
        with pytest.raises(ValueError, match="essential pose solver"):
            model.predict(S, T, K, motion_prior="forward")  # tiny_config's default: the paper's regression


class TestBadInputs:
    @pytest.mark.parametrize("args,kwargs,match", [
        ((_S[:, :1], _T, _K), {}, "source"),
        ((_S, _T[:, :, :2], _K), {}, "targets"),
        ((_S, _T[:, :0], _K), {}, "N = 0"),
        ((_S, _T[..., :32], _K), {}, "image sizes differ"),
        ((_S, torch.rand(2, 2, 3, 64, 64), _K), {}, "batch"),
        ((_S, _T, _K[0]), {}, "K must be"),
        ((_S, _T, _K * torch.tensor([1.0, 1.0, float("nan")])), {}, "K"),
        ((_S, _T, torch.zeros(1, 3, 3)), {}, "K"),
        ((_S * float("nan"), _T, _K), {}, "source contains non-finite"),
        ((_S, _T * float("inf"), _K), {}, "targets contain non-finite"),
        ((_S, _T, _K), {"T_tgt_src": torch.eye(4).expand(1, 3, 4, 4)}, "T_tgt_src"),
        ((_S, _T, _K), {"pose_known": torch.ones(1, 2, dtype=torch.bool)}, "T_tgt_src is None"),
        ((_S, _T, _K), {"T_tgt_src": 2 * torch.eye(4).expand(1, 2, 4, 4)}, "must be rotations"),
        ((_S, _T, _K), {"T_tgt_src": torch.full((1, 2, 4, 4), float("nan"))}, "non-finite"),
        ((_S, _T, _K), {"T_tgt_src": torch.eye(4).expand(1, 2, 4, 4), "pose_known": torch.ones(1, 2)},
         "pose_known"),
        ((_S, _T, _K), {"view_mask": torch.ones(1, 2)}, "view_mask"),
        ((_S, _T, _K), {"view_mask": torch.zeros(1, 2, dtype=torch.bool)}, "no valid target"),
    ])
    def test_raises(self, model, args, kwargs, match):
        with pytest.raises(ValueError, match=match):
            model.predict(*args, **kwargs)
        with pytest.raises(ValueError, match=match):
            model(*args, **kwargs)

    def test_forward_needs_multiple_of_32(self, model):
        with pytest.raises(ValueError, match="multiple of 32"):
            model(*_rand(1, 1, 60, 64))

    def test_bad_config(self):
        with pytest.raises(ValueError, match="config"):
            FMD({"joint": True})  # type: ignore[arg-type]


class TestLoad:
    def test_default_missing_names_path_and_command(self, monkeypatch, tmp_path):
        missing = tmp_path / "fmd_default.pt"
        monkeypatch.setattr(fmnet.model, "DEFAULT_WEIGHTS", missing)
        with pytest.raises(FileNotFoundError, match="fmd train") as exc:
            fmnet.load()
        assert str(missing) in str(exc.value)
        with pytest.raises(FileNotFoundError, match="not found"):
            fmnet.load(tmp_path / "nope.pt")

    def test_default_path(self):
        assert DEFAULT_WEIGHTS.name == "fmd_default.pt" and DEFAULT_WEIGHTS.parent.name == "weights"

    def test_load_gives_eval_model(self, tmp_path):
        path = FMD(tiny_config()).train().save(tmp_path / "m.pt")
        m = fmnet.load(path)
        assert isinstance(m, FMD) and not m.training
