"""Tests for fmgeo.losses: multi-level flow, motion, scale-invariant berHu and gradient depth losses."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as nnf

import fmgeo

DT = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


class TestResampleFlow:
    def test_constant_field_is_divided_by_scale(self):
        gt = torch.tensor([8.0, -4.0], dtype=DT).view(1, 2, 1, 1).expand(1, 2, 16, 24)
        out, valid = fmgeo.resample_flow(gt, None, (4, 6))
        assert torch.allclose(out, torch.tensor([2.0, -1.0], dtype=DT).view(1, 2, 1, 1).expand(1, 2, 4, 6))
        assert valid.all()

    def test_masked_average(self):
        gt = torch.zeros(1, 2, 2, 2, dtype=DT)
        gt[0, 0, 0, 0] = 10.0
        gt[0, 0, 1, 1] = 1e6  # invalid, must not leak
        valid = torch.tensor([[[[1.0, 1.0], [1.0, 0.0]]]], dtype=DT)
        out, v = fmgeo.resample_flow(gt, valid, (1, 1))
        assert abs(out[0, 0, 0, 0].item() - 10.0 / 3 / 2) < 1e-12, f"got {out[0, 0, 0, 0].item()}"
        assert v.item() == 1.0


class TestResampleDepth:
    def test_log_area_average_and_mask(self):
        depth = torch.tensor([[[[1.0, 4.0], [0.0, float("nan")]]]], dtype=DT)
        logd, valid = fmgeo.resample_depth(depth, None, (1, 1))
        assert valid.item() == 1.0
        assert abs(logd.item() - 0.5 * torch.log(torch.tensor(4.0, dtype=DT)).item()) < 1e-12, \
            f"mean log of the valid pixels (1, 4) should be log 2, got {logd.item()}"
        logd, valid = fmgeo.resample_depth(torch.zeros(1, 1, 4, 4, dtype=DT), None, (2, 2))
        assert not valid.any() and torch.equal(logd, torch.zeros_like(logd))


class TestFlowLoss:
    @pytest.mark.parametrize("lead", [(2,), (2, 3)])
    def test_zero_for_consistent_pyramid(self, lead):
        gt = torch.randn(lead + (2, 16, 16), generator=_gen(), dtype=DT)
        flat = gt.reshape(-1, 2, 16, 16)
        preds = [fmgeo.resample_flow(flat, None, (16 // 2**k, 16 // 2**k))[0].reshape(lead + (2, 16 // 2**k,
                                                                                           16 // 2**k))
                 for k in (3, 2, 1, 0)]
        loss = fmgeo.flow_loss(preds, gt)
        assert loss.ndim == 0 and loss.abs() < 1e-12, f"loss of the resampled ground truth is {loss.item()}"

    def test_value_is_mean_epe_per_level(self):
        gt = torch.zeros(2, 2, 8, 8, dtype=DT)
        pred_full = torch.zeros_like(gt)
        pred_full[:, 0] = 3.0
        pred_full[:, 1] = 4.0
        pred_half = torch.zeros(2, 2, 4, 4, dtype=DT)
        pred_half[:, 1] = 1.0
        loss = fmgeo.flow_loss([pred_half, pred_full], gt, weights=[2.0, 0.5])
        assert abs(loss.item() - (2.0 * 1.0 + 0.5 * 5.0)) < 1e-12, f"loss {loss.item()} != 4.5"

    def test_invalid_pixels_ignored(self):
        g = _gen(1)
        gt = torch.randn(2, 2, 8, 8, generator=g, dtype=DT)
        valid = (torch.rand(2, 1, 8, 8, generator=g) > 0.3).to(DT)
        pred = [torch.randn(2, 2, 4, 4, generator=g, dtype=DT), torch.randn(2, 2, 8, 8, generator=g, dtype=DT)]
        a = fmgeo.flow_loss(pred, gt, valid)
        b = fmgeo.flow_loss(pred, gt + 1e3 * (1 - valid), valid)
        assert abs(a.item() - b.item()) < 1e-9, f"garbage in invalid pixels changes the loss by {abs(a - b).item()}"

    def test_per_level_ground_truth(self):
        gts = [torch.randn(1, 2, 4, 4, generator=_gen(2), dtype=DT), torch.randn(1, 2, 8, 8, generator=_gen(3),
                                                                                dtype=DT)]
        assert fmgeo.flow_loss(gts, gts).abs() < 1e-15
        assert fmgeo.flow_loss([g + 1 for g in gts], gts) > 0

    def test_gradient_finite(self):
        pred = torch.zeros(1, 2, 4, 4, dtype=DT, requires_grad=True)  # equals gt: norm has a kink at 0
        fmgeo.flow_loss([pred], torch.zeros(1, 2, 8, 8, dtype=DT)).backward()
        assert torch.isfinite(pred.grad).all()

    def test_gradcheck(self):
        pred = torch.randn(1, 2, 3, 3, generator=_gen(4), dtype=DT, requires_grad=True)
        gt = torch.randn(1, 2, 6, 6, generator=_gen(5), dtype=DT)
        assert torch.autograd.gradcheck(lambda p: fmgeo.flow_loss([p], gt), (pred,))

    def test_bad_input(self):
        gt = torch.zeros(2, 2, 8, 8)
        with pytest.raises(ValueError, match="pred_flows"):
            fmgeo.flow_loss([], gt)
        with pytest.raises(ValueError, match="leading"):
            fmgeo.flow_loss([torch.zeros(3, 2, 4, 4)], gt)
        with pytest.raises(ValueError, match="weights"):
            fmgeo.flow_loss([torch.zeros(2, 2, 4, 4)], gt, weights=[1.0, 2.0])
        with pytest.raises(ValueError, match="valid"):
            fmgeo.flow_loss([torch.zeros(2, 2, 4, 4)], gt, torch.ones(2, 1, 4, 4))
        with pytest.raises(ValueError, match="gt_flow.*non-finite"):
            fmgeo.flow_loss([torch.zeros(2, 2, 4, 4)], gt * float("nan"))


class TestMotionLoss:
    def test_value(self):
        r_gt = torch.zeros(2, 3, dtype=DT)
        t_gt = torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]], dtype=DT)
        r = [r_gt + torch.tensor([0.3, 0.4, 0.0], dtype=DT), r_gt]
        t = [torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=DT), torch.tensor([[0.0, 0.0, 1.0],
                                                                                      [0.0, 1.0, 0.0]], dtype=DT)]
        loss = fmgeo.motion_loss(r, t, r_gt, t_gt)
        expect = 0.5 + (0.0 + 2 ** 0.5) / 2  # level 1: |dr| = 0.5; level 2: one translation off by sqrt(2)
        assert abs(loss.item() - expect) < 1e-12, f"loss {loss.item()} != {expect}"

    def test_mask_and_leading_dims(self):
        g = _gen(6)
        r_gt, t_gt = torch.randn(2, 3, 3, generator=g, dtype=DT), torch.randn(2, 3, 3, generator=g, dtype=DT)
        r, t = r_gt.clone(), nnf.normalize(t_gt, dim=-1)
        r[1, 2] += 5.0
        mask = torch.ones(2, 3, dtype=torch.bool)
        mask[1, 2] = False
        assert fmgeo.motion_loss(r, t, r_gt, t_gt, mask=mask).abs() < 1e-12
        assert fmgeo.motion_loss(r, t, r_gt, t_gt) > 0

    def test_zero_translation_gt_is_finite(self):
        t = torch.randn(1, 3, dtype=DT, requires_grad=True)
        loss = fmgeo.motion_loss(torch.zeros(1, 3), t, torch.zeros(1, 3), torch.zeros(1, 3, dtype=DT))
        loss.backward()
        assert torch.isfinite(loss) and torch.isfinite(t.grad).all()

    def test_gradcheck(self):
        g = _gen(7)
        r, t = torch.randn(2, 3, generator=g, dtype=DT), torch.randn(2, 3, generator=g, dtype=DT)
        r_gt, t_gt = torch.randn(2, 3, generator=g, dtype=DT), torch.randn(2, 3, generator=g, dtype=DT)
        assert torch.autograd.gradcheck(lambda r, t: fmgeo.motion_loss([r], [t], r_gt, t_gt),
                                        (r.requires_grad_(), t.requires_grad_()))

    def test_bad_input(self):
        z = torch.zeros(2, 3)
        with pytest.raises(ValueError, match="levels"):
            fmgeo.motion_loss([z, z], [z], z, z)
        with pytest.raises(ValueError, match="r_pred"):
            fmgeo.motion_loss(torch.zeros(3, 3), z, z, z)
        with pytest.raises(ValueError, match="mask"):
            fmgeo.motion_loss(z, z, z, z, mask=torch.ones(3))


class TestBerhu:
    def test_as_printed(self):
        x = torch.tensor([-3.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0])
        assert berhu_ref(x).tolist() == fmgeo.berhu(x).tolist()


def berhu_ref(x):
    return torch.tensor([abs(v) if abs(v) <= 1 else v * v for v in x.tolist()])


def _depth_pair(seed=0, B=2, H=8, W=8):
    g = _gen(seed)
    gt = 1 + 9 * torch.rand(B, 1, H, W, generator=g, dtype=DT)
    return gt, g


class TestScaleInvariantDepthLoss:
    def test_zero_for_scaled_truth_and_scale_invariant(self):
        gt, g = _depth_pair()
        loss = fmgeo.scale_invariant_depth_loss(torch.log(gt) + 1.7, gt)
        assert loss.abs() < 1e-12, f"loss of a scaled ground truth is {loss.item()}"
        pred = torch.randn(2, 1, 8, 8, generator=g, dtype=DT)
        a = fmgeo.scale_invariant_depth_loss(pred, gt)
        b = fmgeo.scale_invariant_depth_loss(pred - 3.0, gt)
        assert abs(a.item() - b.item()) < 1e-12, "adding a constant to log depth must not change the loss"

    def test_value_against_reference(self):
        gt, g = _depth_pair(1, B=1, H=4, W=4)
        gt[0, 0, 0, 0] = 0.0  # invalid
        pred = torch.randn(1, 1, 4, 4, generator=g, dtype=DT)
        m = gt > 0
        e = pred[m] - torch.log(gt[m])
        e = e - e.mean()
        ref = torch.where(e.abs() <= 1, e.abs(), e * e).mean()
        got = fmgeo.scale_invariant_depth_loss(pred, gt)
        assert abs(got.item() - ref.item()) < 1e-12, f"{got.item()} != reference {ref.item()}"

    def test_lower_resolution_and_list(self):
        gt, g = _depth_pair(2, H=16, W=16)
        # Ground truth is resampled by area-averaging log depth: the pooled log truth has zero loss.
        preds = [nnf.avg_pool2d(torch.log(gt), k) for k in (4, 2)]
        loss = fmgeo.scale_invariant_depth_loss(preds, gt)
        assert loss.abs() < 1e-12, f"area-pooled log truth should match exactly (loss {loss.item()})"
        off = fmgeo.scale_invariant_depth_loss([preds[0] + 0.1 * torch.randn(2, 1, 4, 4, generator=g, dtype=DT),
                                                preds[1]], gt)
        single = fmgeo.scale_invariant_depth_loss(preds[1], gt)
        assert off > 0 and single.abs() < 1e-12, "a list must sum the per-level losses"

    def test_gradcheck(self):
        gt, g = _depth_pair(3, B=1, H=4, W=4)
        pred = (torch.log(gt) + 1.5 * torch.randn(1, 1, 4, 4, generator=g, dtype=DT)).requires_grad_()
        assert torch.autograd.gradcheck(lambda p: fmgeo.scale_invariant_depth_loss(p, gt), (pred,))

    def test_all_invalid_is_zero_and_finite(self):
        pred = torch.zeros(1, 1, 4, 4, dtype=DT, requires_grad=True)
        loss = fmgeo.scale_invariant_depth_loss(pred, torch.zeros(1, 1, 4, 4, dtype=DT))
        loss.backward()
        assert loss == 0 and torch.isfinite(pred.grad).all()

    def test_bad_input(self):
        with pytest.raises(ValueError, match="log_depth_pred"):
            fmgeo.scale_invariant_depth_loss(torch.zeros(1, 2, 4, 4), torch.ones(1, 1, 4, 4))
        with pytest.raises(ValueError, match="leading"):
            fmgeo.scale_invariant_depth_loss(torch.zeros(2, 1, 4, 4), torch.ones(1, 1, 4, 4))
        with pytest.raises(ValueError, match="mask"):
            fmgeo.scale_invariant_depth_loss(torch.zeros(1, 1, 4, 4), torch.ones(1, 1, 4, 4), torch.ones(2))


class TestDepthGradientLoss:
    def test_zero_for_scaled_truth(self):
        gt, _ = _depth_pair(4)
        assert fmgeo.depth_gradient_loss(torch.log(gt) - 0.4, gt).abs() < 1e-12

    def test_value_against_reference(self):
        gt, g = _depth_pair(5, B=1, H=4, W=5)
        gt[0, 0, 1, 1] = 0.0
        pred = torch.randn(1, 1, 4, 5, generator=g, dtype=DT)
        m = (gt > 0).to(DT)
        e = (pred - torch.log(gt.clamp_min(1e-9))) * m
        vx, vy = m[..., 1:] * m[..., :-1], m[..., 1:, :] * m[..., :-1, :]
        ref = (((e[..., 1:] - e[..., :-1]).abs() * vx).sum() + ((e[..., 1:, :] - e[..., :-1, :]).abs() * vy).sum())
        ref = ref / (vx.sum() + vy.sum())
        got = fmgeo.depth_gradient_loss(pred, gt)
        assert abs(got.item() - ref.item()) < 1e-12, f"{got.item()} != reference {ref.item()}"

    def test_gradcheck(self):
        gt, g = _depth_pair(6, B=2, H=3, W=4)
        pred = torch.randn(2, 1, 3, 4, generator=g, dtype=DT, requires_grad=True)
        assert torch.autograd.gradcheck(lambda p: fmgeo.depth_gradient_loss(p, gt), (pred,))

    def test_bad_input(self):
        with pytest.raises(ValueError, match="depth_gt"):
            fmgeo.depth_gradient_loss(torch.zeros(1, 1, 4, 4), torch.ones(1, 4, 4))
