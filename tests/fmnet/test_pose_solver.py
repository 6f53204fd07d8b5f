"""The inference settings of the essential pose head (fmnet/pose_solver.py): confidences at the solve's stride and
the Gauss-Newton refinement at the finest pose level only in eval mode (``FlowMotionConfig.pose_eval_refine``)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import fmgeo
import fmnet
from fmnet.checkpoint import PARAMETER_FREE_FIELDS, load_into
from fmnet.pose_solver import EssentialPoseHead
from tests.fmnet._pair import render_pair, tiny_config


def _noisy_flow(H: int = 48, W: int = 64):
    p = render_pair(H, W, dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    flow = p.flow[:, 0] + 0.3 * torch.randn(p.flow[:, 0].shape, generator=g, dtype=torch.float64)
    return p, flow


def _dense_reference(head: EssentialPoseHead, feats: torch.Tensor, flow: torch.Tensor, K: torch.Tensor,
                     stride: int, steps: int):
    """The pose head as it was: confidences of every pixel, then the solve on every ``stride``-th."""
    h, w = flow.shape[-2:]
    scale = flow.new_tensor([2.0 / (w - 1), 2.0 / (h - 1)]).reshape(1, 2, 1, 1)
    weights = torch.sigmoid(head.logit(head.hidden(torch.cat([feats, flow * scale], dim=1))))
    R, t = fmgeo.pose_from_flow(flow, K, weights, head.iterations, head.sigma_px, steps, stride=stride)
    return R, t, weights


class TestStridedConfidences:
    def test_same_confidences_pose_and_gradient_as_the_dense_conv(self):
        """With a stride > 1 the head evaluates its 3x3 conv at the solved pixels only: the same confidences
        there, the same pose and the same gradient w.r.t. its parameters and the features."""
        torch.manual_seed(0)
        p, flow = _noisy_flow()
        head = EssentialPoseHead(6, 4, max_points=48 * 64 // 9 + 1, refine_steps=2).double()  # stride 3
        torch.nn.init.normal_(head.logit.weight, std=0.5)  # confidences that vary over the image
        feats = torch.randn(1, 6, 48, 64, dtype=torch.float64, requires_grad=True)
        r, t, R, w = head(feats, flow, p.K)
        R_ref, t_ref, w_ref = _dense_reference(head, feats, flow, p.K, 3, 2)
        assert w.shape == (1, 1, 48, 64)
        assert torch.allclose(w[..., ::3, ::3], w_ref[..., ::3, ::3], atol=1e-12)
        unused = torch.ones_like(w, dtype=torch.bool)
        unused[..., ::3, ::3] = False
        assert bool((w[unused] == 0).all())
        assert torch.allclose(R, R_ref, atol=1e-10) and torch.allclose(t, t_ref, atol=1e-10)
        params = [feats, *head.parameters()]
        g = torch.autograd.grad((R * torch.arange(9.0, dtype=R.dtype).reshape(3, 3)).sum() + t.sum(), params)
        g_ref = torch.autograd.grad((R_ref * torch.arange(9.0, dtype=R.dtype).reshape(3, 3)).sum() + t_ref.sum(),
                                    params)
        for a, b in zip(g, g_ref):
            assert torch.allclose(a, b, atol=1e-9, rtol=1e-6)

    @pytest.mark.parametrize("H,W", [(47, 61), (64, 80)])
    def test_odd_sizes_stride_two(self, H, W):
        torch.manual_seed(0)
        p, flow = _noisy_flow(H, W)
        head = EssentialPoseHead(6, 4, max_points=H * W // 4 + 1).double()  # stride 2
        feats = torch.randn(1, 6, H, W, dtype=torch.float64)
        with torch.no_grad():
            _, t, R, w = head(feats, flow, p.K)
            R_ref, t_ref, w_ref = _dense_reference(head, feats, flow, p.K, 2, 0)
        assert torch.allclose(w[..., ::2, ::2], w_ref[..., ::2, ::2], atol=1e-12)
        assert torch.allclose(R, R_ref, atol=1e-10) and torch.allclose(t, t_ref, atol=1e-10)


class TestEvalRefine:
    def test_eval_steps_in_eval_mode_only(self):
        """``eval_refine_steps`` replaces ``refine_steps`` in eval mode; training mode keeps ``refine_steps``."""
        torch.manual_seed(0)
        p, flow = _noisy_flow()
        feats = torch.zeros(1, 6, 48, 64, dtype=torch.float64)
        fast = EssentialPoseHead(6, 4, refine_steps=4, eval_refine_steps=0).double()
        plain = EssentialPoseHead(6, 4, refine_steps=0).double()
        refined = EssentialPoseHead(6, 4, refine_steps=4).double()
        plain.load_state_dict(fast.state_dict())
        refined.load_state_dict(fast.state_dict())
        with torch.no_grad():
            R_eval = fast.eval()(feats, flow, p.K)[2]
            R_train = fast.train()(feats, flow, p.K)[2]
            R_plain, R_refined = plain(feats, flow, p.K)[2], refined(feats, flow, p.K)[2]
        assert torch.equal(R_eval, R_plain) and torch.equal(R_train, R_refined)
        assert not torch.allclose(R_plain, R_refined, atol=1e-9)  # the refinement moved the pose

    def test_config_wires_the_coarse_levels(self):
        base = tiny_config()
        flow = dataclasses.replace(base.flow, pose_solver="essential", pose_refine_steps=3)
        nets = {mode: fmnet.FlowMotionNet(base.replace(flow=dataclasses.replace(flow, pose_eval_refine=mode)))
                for mode in ("all", "finest")}
        assert {lv: h.eval_refine_steps for lv, h in nets["finest"].pose_heads.items()} == {"3": 0, "2": 0, "1": None}
        assert all(h.eval_refine_steps is None for h in nets["all"].pose_heads.values())
        assert all(h.refine_steps == 3 for net in nets.values() for h in net.pose_heads.values())

    def test_bad_value_and_parameter_free(self):
        with pytest.raises(ValueError, match="pose_eval_refine"):
            fmnet.FlowMotionConfig(pose_eval_refine="coarse")
        assert "flow.pose_eval_refine" in PARAMETER_FREE_FIELDS
        base = tiny_config()
        flow = dataclasses.replace(base.flow, pose_solver="essential", pose_refine_steps=2)
        trained = fmnet.FMD(base.replace(flow=flow))
        fast = fmnet.FMD(base.replace(flow=dataclasses.replace(flow, pose_eval_refine="finest")))
        ckpt = {"config": trained.config.to_dict(), "state_dict": trained.state_dict()}
        with pytest.raises(ValueError, match="pose_eval_refine"):
            load_into(fast, ckpt)
        load_into(fast, ckpt, ignore_fields=PARAMETER_FREE_FIELDS)
        assert fast.config.flow.pose_eval_refine == "finest"

    def test_old_checkpoint_config_gets_all(self):
        d = tiny_config().to_dict()
        del d["flow"]["pose_eval_refine"]  # a checkpoint written before the field existed
        assert fmnet.FMDConfig.from_dict(d).flow.pose_eval_refine == "all"
