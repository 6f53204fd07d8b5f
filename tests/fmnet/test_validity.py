"""FMDResult.valid / parallax_deg: where the motion determines depth; predict refuses 0..255 images and t = 0."""

from __future__ import annotations

import pytest
import torch

import fmgeo
import fmnet
from fmnet.model import parallax_validity

DT = torch.float64
K = torch.tensor([[[64.0, 0.0, 31.5], [0.0, 64.0, 15.5], [0.0, 0.0, 1.0]]], dtype=DT)


def _motion(rot_y=0.05, t=(0.3, 0.0, 0.05)):
    R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, rot_y, 0.0]], dtype=DT))
    return R, torch.tensor([t], dtype=DT)


class TestParallaxValidity:
    def test_translation_gives_valid_pixels_with_the_true_parallax(self):
        R, t = _motion()
        depth = torch.full((1, 1, 32, 64), 3.0, dtype=DT)
        flow = fmgeo.rigid_flow(depth, K, R, t)
        valid, par = parallax_validity(flow[:, None], K, R[:, None], t[:, None])
        assert valid.shape == (1, 1, 32, 64) and valid.dtype == torch.bool
        assert bool(valid.all()), f"{int((~valid).sum())} pixels of a translating camera are invalid"
        # centre pixel: the angle at the point between the rays to both camera centres
        C_t = -(R[0].T @ t[0])
        Xc = fmgeo.unproject_depth(depth, K)[0, :, 15, 31]
        ang = torch.rad2deg(torch.acos(torch.nn.functional.cosine_similarity(Xc, Xc - C_t, dim=0)))
        assert abs(float(par[0, 0, 15, 31]) - float(ang)) < 1e-6, (float(par[0, 0, 15, 31]), float(ang))

    @pytest.mark.parametrize("case", ["pure rotation", "copy of the source"])
    def test_degenerate_motion_has_no_valid_pixel(self, case):
        R, t = _motion()
        depth = torch.full((1, 1, 32, 64), 3.0, dtype=DT)
        if case == "pure rotation":
            flow = fmgeo.rigid_flow(depth, K, R, torch.zeros_like(t))
        else:
            flow, R = torch.zeros(1, 2, 32, 64, dtype=DT), torch.eye(3, dtype=DT)[None]
        valid, par = parallax_validity(flow[:, None], K, R[:, None], t[:, None])  # a unit t is still predicted
        assert not bool(valid.any()), f"{case}: {int(valid.sum())} pixels called valid"
        assert float(par.max()) == 0.0

    def test_view_mask_drops_a_target(self):
        R, t = _motion()
        depth = torch.full((1, 1, 32, 64), 3.0, dtype=DT)
        good = fmgeo.rigid_flow(depth, K, R, t)
        flows = torch.stack([torch.zeros_like(good), good], 1)
        Rs, ts = torch.stack([torch.eye(3, dtype=DT)[None], R], 1), torch.cat([t, t])[None]
        assert bool(parallax_validity(flows, K, Rs, ts)[0].all())
        mask = torch.tensor([[True, False]])
        assert not bool(parallax_validity(flows, K, Rs, ts, view_mask=mask)[0].any())


class TestPredict:
    @pytest.fixture(scope="class")
    def model(self):
        torch.manual_seed(0)
        return fmnet.FMD(fmnet.FMDConfig.small()).eval()

    def test_result_has_validity(self, model):
        Kf = K.float()
        res = model.predict(torch.rand(1, 3, 32, 64), torch.rand(1, 1, 3, 32, 64), Kf)
        assert res.valid.shape == (1, 1, 32, 64) and res.valid.dtype == torch.bool
        assert res.parallax_deg.shape == (1, 1, 32, 64) and bool((res.parallax_deg >= 0).all())
        # identical target, known pose with a translation: zero flow does not triangulate
        T = torch.eye(4).repeat(1, 1, 1, 1)
        T[..., 0, 3] = 1.0
        img = torch.rand(1, 3, 32, 64)
        res = model.predict(img, img[:, None], Kf, T_tgt_src=T)
        frac = float(res.valid.float().mean())
        assert frac < 0.5, f"{frac:.0%} of a copy of the source called valid"

    def test_refuses_8bit_values_and_zero_translation(self, model):
        Kf = K.float()
        with pytest.raises(ValueError, match=r"source must hold values in \[0, 1\].*255"):
            model.predict(torch.rand(1, 3, 32, 64) * 255, torch.rand(1, 1, 3, 32, 64), Kf)
        with pytest.raises(ValueError, match="zero translation"):
            model.predict(torch.rand(1, 3, 32, 64), torch.rand(1, 1, 3, 32, 64), Kf,
                          T_tgt_src=torch.eye(4).repeat(1, 1, 1, 1))
