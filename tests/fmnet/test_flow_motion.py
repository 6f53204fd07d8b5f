"""Tests of fmnet.flow_motion: shapes, cost volumes per level, the joint=False ablation, gradients through the
epipolar sampling into the pose heads, known-pose substitution and calibrated correspondences."""

from __future__ import annotations

import pytest
import torch

import fmgeo
from fmnet.flow_motion import FlowMotionNet, calibrated_correspondences
from tests.fmnet._pair import make_K, render_pair, tiny_config


def _inputs(B=2, N=2, H=64, W=64, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, 3, H, W, generator=g, dtype=dtype), torch.rand(B, N, 3, H, W, generator=g, dtype=dtype),
            make_K(B, H, W, dtype=dtype))


class _Spy:
    """Wraps a function and records the shape of its first argument at every call."""

    def __init__(self, fn):
        self.fn, self.calls = fn, []

    def __call__(self, *args, **kwargs):
        out = self.fn(*args, **kwargs)
        self.calls.append((tuple(args[0].shape), out.shape[1]))
        return out


def _spy(monkeypatch):
    spies = {name: _Spy(getattr(fmgeo, name)) for name in ("window_cost_volume", "epipolar_cost_volume",
                                                           "regularize_flow")}
    for name, s in spies.items():
        monkeypatch.setattr(fmgeo, name, s)
    return spies


class TestFlowMotionNet:
    @pytest.mark.parametrize("B,N", [(1, 1), (2, 3)])
    def test_shapes(self, B, N):
        net = FlowMotionNet(tiny_config())
        out = net(*_inputs(B, N, 64, 96))
        assert [tuple(f.shape) for f in out["flows"]] == [(B, N, 2, 64 >> lv, 96 >> lv) for lv in range(5, 0, -1)]
        assert len(out["rotations"]) == len(out["translations"]) == 3
        for r, t in zip(out["rotations"], out["translations"]):
            assert r.shape == t.shape == (B, N, 3)
            err = (t.norm(dim=-1) - 1).abs().max().item()
            assert err < 1e-5, f"translation not unit length (off by {err})"
        assert out["R"].shape == (B, N, 3, 3) and out["t"].shape == (B, N, 3)
        assert out["features"].shape[:2] == (B * N, net.feature_channels)

    def test_joint_cost_volumes(self, monkeypatch):
        spies = _spy(monkeypatch)
        net = FlowMotionNet(tiny_config())
        assert [net.cost_channels(lv) for lv in range(5, 0, -1)] == [81, 81, 81, 45, 21]
        assert net.epipolar_levels == (1, 2) and net.pose_levels == (3, 2, 1)
        assert sorted(net.pose_heads.keys()) == ["1", "2", "3"]
        net(*_inputs(1, 2))
        win = [(shape[-1], d) for shape, d in spies["window_cost_volume"].calls]
        epi = [(shape[-1], d) for shape, d in spies["epipolar_cost_volume"].calls]
        assert win == [(2, 81), (4, 81), (8, 81)], f"window cost volumes (width, samples): {win}"
        assert epi == [(16, 45), (32, 21)], f"epipolar cost volumes (width, samples): {epi}"
        assert len(spies["regularize_flow"].calls) >= 2

    def test_ablation_joint_false(self, monkeypatch):
        spies = _spy(monkeypatch)
        net = FlowMotionNet(tiny_config(joint=False))
        assert [net.cost_channels(lv) for lv in range(5, 0, -1)] == [81] * 5
        assert net.epipolar_levels == () and net.pose_levels == (1,)
        assert list(net.pose_heads.keys()) == ["1"]
        assert [net.estimators[str(lv)].cost_channels for lv in (2, 1)] == [81, 81]
        out = net(*_inputs(1, 2))
        assert len(spies["window_cost_volume"].calls) == 5
        assert spies["epipolar_cost_volume"].calls == [] and spies["regularize_flow"].calls == []
        assert len(out["rotations"]) == 1 and out["rotations"][0].shape == (1, 2, 3)

    def test_project_flow_false_searches_the_unprojected_flow(self, monkeypatch):
        import dataclasses

        cfg = tiny_config()
        torch.manual_seed(0)
        net = FlowMotionNet(cfg)
        free = FlowMotionNet(cfg.replace(flow=dataclasses.replace(cfg.flow, project_flow=False)))
        free.load_state_dict(net.state_dict(), strict=True)  # parameter-free: the same weights fit
        x = _inputs(1, 2)
        spies = _spy(monkeypatch)
        a, b = net(*x), free(*x)
        assert len(spies["regularize_flow"].calls) == 2, "only the projecting network projects (levels 2 and 1)"
        assert [d for _, d in spies["epipolar_cost_volume"].calls] == [45, 21, 45, 21]
        for lv in range(3):  # levels 5..3 do not use a pose
            assert torch.equal(a["flows"][lv], b["flows"][lv])
        d = (a["flows"][-1] - b["flows"][-1]).abs().max().item()
        assert d > 1e-6, "without the projection the level-1 flow must differ"
        with pytest.raises(ValueError, match="project_flow"):
            dataclasses.replace(cfg.flow, project_flow="no")

    def test_pose_passes_rerun_the_epipolar_levels_along_the_finest_pose(self, monkeypatch):
        import dataclasses

        cfg = tiny_config()
        torch.manual_seed(0)
        net = FlowMotionNet(cfg)
        twice = FlowMotionNet(cfg.replace(flow=dataclasses.replace(cfg.flow, pose_passes=2)))
        twice.load_state_dict(net.state_dict(), strict=True)  # parameter-free
        x = _inputs(1, 2)
        spies = _spy(monkeypatch)
        a = net(*x)
        n_one = len(spies["epipolar_cost_volume"].calls)
        seen: list[torch.Tensor] = []
        real_f = fmgeo.fundamental_from_pose
        monkeypatch.setattr(fmgeo, "fundamental_from_pose", lambda K1, K2, R, t: seen.append(R.detach()) or
                            real_f(K1, K2, R, t))
        b = twice(*x)
        assert n_one == 2 and [d for _, d in spies["epipolar_cost_volume"].calls[n_one:]] == [45, 21, 45, 21]
        # pass 2's level 2 samples along pass 1's level-1 pose
        assert len(seen) == 4 and torch.allclose(seen[2], a["R"][0].reshape(-1, 3, 3), atol=1e-6)
        for lv in range(3):  # levels 5..3 run once
            assert torch.equal(a["flows"][lv], b["flows"][lv])
        assert len(b["rotations"]) == 3 and b["rotations"][-1].shape == (1, 2, 3)
        assert (a["flows"][-1] - b["flows"][-1]).abs().max().item() > 1e-6
        with pytest.raises(ValueError, match="pose_passes"):
            dataclasses.replace(cfg.flow, pose_passes=0)

    @pytest.mark.parametrize("normalize", [False, True])
    def test_normalize_features(self, monkeypatch, normalize):
        """With normalize_features the cost volumes correlate per-pixel unit features times sqrt(C)."""
        import dataclasses

        norms = []

        def record(fn):
            def wrapped(f_src, f_tgt, *args, **kwargs):
                norms.append((f_src.norm(dim=1) / f_src.shape[1] ** 0.5, f_tgt.norm(dim=1) / f_tgt.shape[1] ** 0.5))
                return fn(f_src, f_tgt, *args, **kwargs)
            return wrapped

        for name in ("window_cost_volume", "epipolar_cost_volume"):
            monkeypatch.setattr(fmgeo, name, record(getattr(fmgeo, name)))
        cfg = tiny_config()
        cfg = cfg.replace(flow=dataclasses.replace(cfg.flow, normalize_features=normalize))
        torch.manual_seed(0)
        FlowMotionNet(cfg)(*_inputs(1, 1))
        assert len(norms) == 5
        for level, (ns, nt) in enumerate(norms):
            for n in (ns, nt):
                unit = (n - 1).abs().max().item()
                if normalize:
                    assert unit < 1e-4, f"cost volume {level}: feature norm / sqrt(C) off 1 by {unit}"
                else:
                    assert unit > 1e-2, f"cost volume {level}: raw features unexpectedly unit-norm"

    def test_small_preset_normalizes_paper_does_not(self):
        import fmnet

        assert fmnet.FMDConfig.small().flow.normalize_features
        assert not fmnet.FMDConfig().flow.normalize_features

    def test_joint_changes_the_computation(self):
        torch.manual_seed(0)
        a = FlowMotionNet(tiny_config())
        b = FlowMotionNet(tiny_config(joint=False))
        assert a.estimators["1"].in_channels - b.estimators["1"].in_channels == 21 - 81

    def test_flow_loss_reaches_coarse_pose_heads(self):
        """The authors' code cut the gradient from R, t into the sampling; here the level-1 flow alone trains the
        level-3 and level-2 pose heads, through the epipolar sampling and regularisation."""
        torch.manual_seed(0)
        p = render_pair(64, 64)
        net = FlowMotionNet(tiny_config())
        out = net(p.source, p.targets, p.K)
        (out["flows"][-1] - p.flow[:, :, :, ::2, ::2] / 2).norm(dim=2).mean().backward()
        for level in ("3", "2"):
            g = sum(q.grad.abs().sum().item() for q in net.pose_heads[level].parameters() if q.grad is not None)
            assert g > 0, f"pose head {level} got no gradient from the level-1 flow loss"

    def test_known_pose_replaces_sampling_pose(self):
        torch.manual_seed(0)
        p = render_pair(64, 64, num_targets=2)
        net = FlowMotionNet(tiny_config())
        R_gt, t_gt = p.T_tgt_src[..., :3, :3], p.T_tgt_src[..., :3, 3]
        known = torch.tensor([[True, False]])
        out = net(p.source, p.targets, p.K, R_gt, t_gt, known)
        assert torch.allclose(out["R"][0, 0], R_gt[0, 0]) and torch.allclose(out["t"][0, 0], t_gt[0, 0])
        own = fmgeo.axis_angle_to_matrix(out["rotations"][-1][0, 1])
        assert torch.allclose(out["R"][0, 1], own, atol=1e-6), "unknown pose must stay the network's"
        base = net(p.source, p.targets, p.K)
        d = (out["flows"][-1][0, 0] - base["flows"][-1][0, 0]).abs().max().item()
        assert d > 1e-6, "a known pose must change the epipolar sampling (level-1 flow unchanged)"
        d1 = (out["flows"][-1][0, 1] - base["flows"][-1][0, 1]).abs().max().item()
        assert d1 < 1e-5, f"the unknown target's flow changed by {d1}"
        # With all poses known, the flow loss does not reach the coarse pose heads (their pose is not used).
        net.zero_grad()
        out = net(p.source, p.targets, p.K, R_gt, t_gt, torch.ones(1, 2, dtype=torch.bool))
        out["flows"][-1].abs().mean().backward()
        g = sum(q.grad.abs().sum().item() for q in net.pose_heads["3"].parameters() if q.grad is not None)
        assert g == 0, f"pose head 3 got gradient {g} although its pose was replaced"

    def test_float64(self):
        net = FlowMotionNet(tiny_config()).double()
        out = net(*_inputs(1, 1, dtype=torch.float64))
        assert out["flows"][-1].dtype == torch.float64 and torch.isfinite(out["flows"][-1]).all()


class TestCalibratedCorrespondences:
    @pytest.mark.parametrize("M", [1, 3])
    def test_matches_inverse_K(self, M):
        g = torch.Generator().manual_seed(M)
        H, W = 5, 7
        K = make_K(M, H, W, dtype=torch.float64)
        K[:, 0, 1] = 0.3  # skew
        K[:, 0, 0] += torch.rand(M, generator=g, dtype=torch.float64) * 4
        flow = torch.randn(M, 2, H, W, generator=g, dtype=torch.float64)
        out = calibrated_correspondences(flow, K)
        assert out.shape == (M, 4, H, W)
        x = fmgeo.pixel_grid(H, W, dtype=torch.float64)
        for pts, sl in ((x.expand(M, 2, H, W), slice(0, 2)), (x + flow, slice(2, 4))):
            hom = torch.cat([pts, torch.ones(M, 1, H, W, dtype=torch.float64)], 1).flatten(2)
            ref = (torch.linalg.inv(K) @ hom)[:, :2].reshape(M, 2, H, W)
            err = (out[:, sl] - ref).abs().max().item()
            assert err < 1e-12, f"channels {sl} differ from K^-1 [x, 1] by {err}"

    def test_gradcheck(self):
        K = make_K(1, 3, 4, dtype=torch.float64)
        flow = torch.randn(1, 2, 3, 4, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda f: calibrated_correspondences(f, K), (flow,))
