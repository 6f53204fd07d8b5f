"""Tests for fmgeo.metrics: DeMoN depth metrics and flow EPE."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import fmgeo

DT = torch.float64
SETTINGS = settings(max_examples=25, deadline=None)


def _numpy_demon(pred: np.ndarray, gt: np.ndarray):
    """Independent reference: mask, least-squares depth scale, then the three metrics."""
    m = np.isfinite(pred) & np.isfinite(gt) & (pred > 0) & (gt > 0)
    p, g = pred[m], gt[m]
    s = np.dot(p, g) / np.dot(p, p)
    d = s * p
    z = np.log(d) - np.log(g)
    return {"l1_inv": np.mean(np.abs(1 / d - 1 / g)), "sc_inv": np.sqrt(np.mean(z**2) - np.mean(z) ** 2),
            "l1_rel": np.mean(np.abs(d - g) / g), "scale": s}


def _depths(B=2, H=6, W=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    gt = 1 + 9 * torch.rand(B, 1, H, W, generator=g, dtype=DT)
    pred = gt * torch.exp(0.2 * torch.randn(B, 1, H, W, generator=g, dtype=DT)) * 3.0
    return pred, gt


class TestDepthMetrics:
    @SETTINGS
    @given(st.integers(0, 10_000), st.floats(0.01, 100.0))
    def test_matches_numpy_reference(self, seed, scale):
        pred, gt = _depths(seed=seed)
        gt[0, 0, 0, :3] = 0.0  # invalid ground truth
        pred[1, 0, 2, 2] = float("nan")  # invalid prediction
        pred[1, 0, 3, 3] = -1.0
        out = fmgeo.depth_metrics(pred * scale, gt)
        for b in range(2):
            ref = _numpy_demon((pred[b] * scale).numpy().ravel(), gt[b].numpy().ravel())
            for k, v in ref.items():
                got = out[k][b].item()
                tol = 1e-9 * max(1.0, abs(v))
                assert abs(got - v) < tol, f"{k}[{b}] = {got}, numpy reference {v}"
        assert out["n_valid"].tolist() == [39, 40], f"valid counts {out['n_valid'].tolist()}"

    def test_perfect_and_scale_invariant(self):
        _, gt = _depths()
        out = fmgeo.depth_metrics(gt * 0.37, gt)
        for k in ("l1_inv", "sc_inv", "l1_rel"):
            assert out[k].abs().max() < 1e-12, f"{k} of a scaled ground truth is {out[k].tolist()}"
        assert torch.allclose(out["scale"], torch.full((2,), 1 / 0.37, dtype=DT))

    def test_scale_choices_are_optimal(self):
        pred, gt = _depths(seed=3)
        p, g = pred[:1], gt[:1]
        for scale, objective in (("depth", lambda s: ((s * p - g) ** 2).sum()),
                                 ("inv_depth", lambda s: ((1 / (s * p) - 1 / g) ** 2).sum()),
                                 ("log", lambda s: ((torch.log(s * p) - torch.log(g)) ** 2).sum())):
            s = fmgeo.depth_metrics(p, g, scale=scale)["scale"].item()
            best = objective(s)
            for f in (0.99, 1.01):
                assert objective(s * f) > best, f"scale={scale}: s={s} is not the least-squares optimum"
        out = fmgeo.depth_metrics(pred, gt, scale="none")
        assert torch.equal(out["scale"], torch.ones(2, dtype=DT))
        ref = (pred - gt).abs().div(gt).mean((1, 2, 3))
        assert torch.allclose(out["l1_rel"], ref)

    def test_mask_and_empty(self):
        pred, gt = _depths()
        mask = torch.zeros_like(gt, dtype=torch.bool)
        mask[0, 0, :3] = True
        out = fmgeo.depth_metrics(pred, gt, mask=mask)
        ref = _numpy_demon(pred[0, 0, :3].numpy().ravel(), gt[0, 0, :3].numpy().ravel())
        assert abs(out["l1_rel"][0].item() - ref["l1_rel"]) < 1e-12, "mask not applied"
        assert math.isnan(out["l1_rel"][1].item()) and out["n_valid"][1] == 0, "an empty element must be NaN"
        mean = fmgeo.depth_metrics(pred, gt, mask=mask, reduction="mean")
        assert mean["l1_rel"].ndim == 0 and abs(mean["l1_rel"].item() - ref["l1_rel"]) < 1e-12, \
            "'mean' must average over the elements that have valid pixels"

    @pytest.mark.parametrize("B", [1, 3])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_shapes(self, B, dtype):
        pred, gt = _depths(B=B)
        out = fmgeo.depth_metrics(pred.to(dtype), gt.to(dtype))
        assert set(out) == {"l1_inv", "sc_inv", "l1_rel", "scale", "n_valid"}
        assert all(v.shape == (B,) for v in out.values())
        out3 = fmgeo.depth_metrics(pred[:, 0].to(dtype), gt[:, 0].to(dtype), reduction="mean")
        assert all(v.ndim == 0 for v in out3.values())

    def test_bad_input(self):
        pred, gt = _depths()
        with pytest.raises(ValueError, match="pred .* and gt"):
            fmgeo.depth_metrics(pred, gt[:1])
        with pytest.raises(ValueError, match="reduction"):
            fmgeo.depth_metrics(pred, gt, reduction="sum")
        with pytest.raises(ValueError, match="scale"):
            fmgeo.depth_metrics(pred, gt, scale="median")
        with pytest.raises(ValueError, match="mask"):
            fmgeo.depth_metrics(pred, gt, mask=torch.ones(3))
        with pytest.raises(ValueError, match="pred"):
            fmgeo.depth_metrics(pred[:, :, 0, 0], gt[:, :, 0, 0])


class TestFlowEpe:
    def test_known_value(self):
        gt = torch.zeros(2, 2, 3, 4, dtype=DT)
        pred = gt.clone()
        pred[0, 0] = 3.0
        pred[0, 1] = 4.0
        assert fmgeo.flow_epe(pred, gt).tolist() == [5.0, 0.0]
        assert fmgeo.flow_epe(pred, gt, reduction="mean").item() == 2.5

    def test_mask_and_leading_dims(self):
        g = torch.Generator().manual_seed(0)
        pred = torch.randn(2, 3, 2, 4, 5, generator=g, dtype=DT)
        gt = torch.randn(2, 3, 2, 4, 5, generator=g, dtype=DT)
        mask = torch.rand(2, 3, 1, 4, 5, generator=g) > 0.5
        epe = fmgeo.flow_epe(pred, gt, mask)
        assert epe.shape == (2, 3)
        err = (pred - gt).norm(dim=2, keepdim=True)
        ref = (err * mask).sum((2, 3, 4)) / mask.sum((2, 3, 4))
        assert torch.allclose(epe, ref), f"masked EPE off by {(epe - ref).abs().max()}"

    def test_empty_mask_is_nan(self):
        epe = fmgeo.flow_epe(torch.ones(1, 2, 2, 2), torch.zeros(1, 2, 2, 2), torch.zeros(1, 1, 2, 2))
        assert torch.isnan(epe).all()

    def test_bad_input(self):
        with pytest.raises(ValueError, match="pred"):
            fmgeo.flow_epe(torch.zeros(1, 3, 2, 2), torch.zeros(1, 3, 2, 2))
        with pytest.raises(ValueError, match="same shape"):
            fmgeo.flow_epe(torch.zeros(1, 2, 2, 2), torch.zeros(2, 2, 2, 2))
        with pytest.raises(ValueError, match="mask"):
            fmgeo.flow_epe(torch.zeros(1, 2, 2, 2), torch.zeros(1, 2, 2, 2), torch.zeros(1, 1, 3, 3))
