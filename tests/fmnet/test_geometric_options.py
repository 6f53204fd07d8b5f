"""The generalisation options of the network: the essential-matrix pose solver and the triangulation-anchored
depth (``FlowMotionConfig.pose_solver``, ``DepthConfig.anchor``)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import fmgeo
import fmnet
from fmnet.depth import fuse_anchors, triangulation_anchor_inputs
from fmnet.pose_solver import EssentialPoseHead
from tests.fmnet._pair import render_pair, tiny_config


def _config(pose_solver="essential", anchor="triangulation", refine=0, **kw):
    c = tiny_config(**kw)
    return c.replace(flow=dataclasses.replace(c.flow, pose_solver=pose_solver, pose_refine_steps=refine),
                     depth=dataclasses.replace(c.depth, anchor=anchor))


class TestConfig:
    def test_unknown_names_refused(self):
        with pytest.raises(ValueError, match="pose_solver"):
            fmnet.FlowMotionConfig(pose_solver="magic")
        with pytest.raises(ValueError, match="anchor"):
            fmnet.DepthConfig(anchor="magic")

    def test_round_trip_and_old_dicts(self):
        c = _config()
        assert fmnet.FMDConfig.from_dict(c.to_dict()) == c
        d = c.to_dict()
        del d["flow"]["pose_solver"], d["depth"]["anchor"]
        old = fmnet.FMDConfig.from_dict(d)  # a checkpoint written before the fields existed
        assert old.flow.pose_solver == "regression" and old.depth.anchor == "none"


class TestEssentialPoseHead:
    def test_true_flow_gives_true_pose_at_start(self):
        """Untrained (all confidences equal), the head solves the pose of an exact rigid flow."""
        p = render_pair(48, 64, dtype=torch.float64)
        head = EssentialPoseHead(6, 4).double()
        feats = torch.zeros(1, 6, 48, 64, dtype=torch.float64)
        r, t, R, w = head(feats, p.flow[:, 0], p.K)
        T = p.T_tgt_src[:, 0]
        assert fmgeo.rotation_error_deg(R, T[:, :3, :3]).item() < 1e-3
        assert fmgeo.translation_error_deg(t, T[:, :3, 3]).item() < 1e-2
        assert torch.allclose(fmgeo.axis_angle_to_matrix(r), R, atol=1e-6)
        assert w.shape == (1, 1, 48, 64) and bool((w > 0).all() and (w < 1).all())


class TestNetwork:
    @pytest.mark.parametrize("pose_solver,anchor,refine", [("essential", "triangulation", 0),
                                                           ("essential", "none", 3),
                                                           ("regression", "triangulation", 0)])
    def test_forward_backward_finite(self, pose_solver, anchor, refine):
        torch.manual_seed(0)
        model = fmnet.FMD(_config(pose_solver, anchor, refine))
        p = render_pair(64, 64, num_targets=2)
        out = model(p.source, p.targets, p.K)
        assert out["R"].shape == (1, 2, 3, 3) and out["depth"].shape == (1, 1, 64, 64)
        assert len(out["rotations"]) == 3
        loss = out["depth"].log().mean() + sum(r.sum() for r in out["rotations"]) + \
            sum(t.sum() for t in out["translations"]) + sum(f.abs().mean() for f in out["flows"])
        loss.backward()
        grads = [q.grad for q in model.parameters() if q.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)

    def test_checkpoint_round_trip(self, tmp_path):
        model = fmnet.FMD(_config()).eval()
        path = model.save(tmp_path / "m.pt")
        again = fmnet.FMD.load(path).eval()
        assert again.config == model.config
        p = render_pair(64, 64)
        a, b = model.predict(p.source, p.targets, p.K), again.predict(p.source, p.targets, p.K)
        assert torch.allclose(a.depth, b.depth)


class TestAnchor:
    def test_zero_residual_is_triangulation(self):
        """With the decoder's outputs zeroed, the anchored network returns the triangulated depth of the flow and
        pose it is given: metric in (known translation of any scale), metric out."""
        torch.manual_seed(0)
        model = fmnet.FMD(_config(anchor="triangulation")).eval()
        model.depth_net.decoder.reset_outputs()
        p = render_pair(64, 64, dtype=torch.float32)
        flow_half = torch.nn.functional.avg_pool2d(p.flow[:, 0], 2) / 2
        K_m, T = p.K, p.T_tgt_src[:, 0]
        for scale in (1.0, 7.5):
            Ts = T.clone()
            Ts[:, :3, 3] *= scale
            with torch.no_grad():
                log_depths = model.depth_net(p.source, flow_half, torch.zeros(1, model.flow_motion.feature_channels,
                                                                               32, 32),
                                             K_m, Ts[:, None, :3, :3], Ts[:, None, :3, 3] / Ts[:, :3, 3].norm(),
                                             None)
            # units of |t| = 1: the anchored depth times |t| is the metric depth
            d = torch.exp(torch.nn.functional.interpolate(log_depths[-1], size=(64, 64), mode="bilinear",
                                                          align_corners=False)) * Ts[:, :3, 3].norm()
            gt = p.depth * scale  # the same flow with a translation `scale` times longer: a scene that much larger
            rel = ((d - gt).abs() / gt)[gt > 0].median()
            assert rel < 0.05, f"scale {scale}: median rel. error {rel:.3f}"

    def test_fuse_anchors_weights_and_fill(self):
        logd = torch.stack([torch.full((1, 4, 4), 1.0), torch.full((1, 4, 4), 3.0)])[None]  # (1, 2, 1, 4, 4)
        w = torch.ones_like(logd)
        w[0, 1] = 3.0
        w[0, :, :, 0, 0] = 0.0  # no view triangulates this pixel
        a = fuse_anchors(logd, w, None)
        assert torch.allclose(a[0, 0, 1, 1], torch.tensor(2.5))
        assert torch.allclose(a[0, 0, 0, 0], torch.tensor(2.5))  # filled with the image median
        a1 = fuse_anchors(logd, w, torch.tensor([[True, False]]))
        assert torch.allclose(a1[0, 0, 1, 1], torch.tensor(1.0))

    def test_fuse_anchors_fill_is_the_lower_median_per_element(self):
        """The holes are filled with each batch element's lower median of its covered pixels (by selection; the
        covered counts differ per element), and with 0 where nothing is covered."""
        g = torch.Generator().manual_seed(3)
        logd = torch.randn(3, 1, 1, 5, 6, generator=g, dtype=torch.float64)
        w = (torch.rand(3, 1, 1, 5, 6, generator=g) > torch.tensor([0.3, 0.6, 1.1])[:, None, None, None, None])
        a = fuse_anchors(logd, w.double(), None)
        for b in range(2):
            covered = logd[b].flatten()[w[b].flatten()]
            med = covered.sort().values[(covered.numel() - 1) // 2]
            holes = ~w[b, 0, 0]
            assert holes.any() and torch.equal(a[b, 0][holes], med.expand(int(holes.sum())))
            assert torch.equal(a[b, 0][~holes], logd[b, 0, 0][~holes])
        assert not w[2].any() and torch.equal(a[2], torch.zeros_like(a[2]))

    def test_inputs_invalid_at_zero_translation(self):
        p = render_pair(32, 32)
        R = p.T_tgt_src[:, 0, :3, :3]
        inputs, logd, w = triangulation_anchor_inputs(p.flow[:, 0], p.K, R, torch.zeros(1, 3))
        assert torch.isfinite(inputs).all() and float(w.abs().max()) == 0.0 and float(inputs[:, 1].max()) == 0.0


def test_onnx_export_of_the_geometric_options(onnx_export, onnx_export_session):
    """The essential solve (inverse iteration instead of eigh while tracing), its Sampson refinement and the
    anchor export to ONNX and agree with predict (the session's shared export, tests/fmnet/conftest.py)."""
    from fmnet.export_onnx import compare_with_predict
    from tests.fmnet.conftest import ONNX_H, ONNX_N, ONNX_W

    model, path = onnx_export
    c = model.config
    assert c.flow.pose_solver == "essential" and c.flow.pose_refine_steps > 0 and c.depth.anchor == "triangulation"
    p = render_pair(ONNX_H, ONNX_W, num_targets=ONNX_N)
    diff = compare_with_predict(model, path, p.source, p.targets, p.K, session=onnx_export_session)
    assert diff["depth_log_ratio_median"] < 0.01, diff
    assert diff["R_max_abs"] < 1e-3, diff
