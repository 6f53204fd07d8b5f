"""Self-supervised losses: SSIM + L1 photometric error, backward warping by a flow, edge-aware smoothness."""

from __future__ import annotations

import pytest
import torch

import fmgeo


def _image(b=2, h=24, w=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g)


def test_identical_images_have_zero_error():
    img = _image()
    assert float(fmgeo.photometric_loss(img, img)) == 0.0
    assert float(fmgeo.ssim(img, img).min()) == pytest.approx(1.0, abs=1e-6)


def test_a_perfect_warp_has_zero_loss_and_a_wrong_one_does_not():
    img = _image(w=40)
    shift = 3
    tgt = torch.roll(img, shifts=shift, dims=-1)  # tgt(x + 3) = img(x)
    flow = torch.zeros(2, 2, 24, 40)
    flow[:, 0] = shift
    warped, inside = fmgeo.warp_by_flow(tgt, flow)
    interior = torch.zeros_like(inside)
    interior[..., 1:-1, 1:40 - shift - 1] = 1  # away from the image border and the wrapped columns (SSIM window)
    assert float(fmgeo.photometric_loss(warped, img, inside * interior)) < 1e-6
    assert float(inside[..., 40 - shift:].max()) == 0.0 and float(inside[..., :40 - shift].min()) == 1.0
    wrong, inside_w = fmgeo.warp_by_flow(tgt, flow + 1.5)
    assert float(fmgeo.photometric_loss(wrong, img, inside_w * interior)) > 0.05


def test_gradients_are_finite():
    img = _image()
    flow = torch.full((2, 2, 24, 32), 0.7, requires_grad=True)
    disp = torch.rand(2, 1, 24, 32, requires_grad=True)
    warped, inside = fmgeo.warp_by_flow(img.flip(-1), flow)
    loss = fmgeo.photometric_loss(warped, img, inside) + fmgeo.edge_aware_smoothness_loss(disp, img) + \
        fmgeo.edge_aware_smoothness_loss(flow / 32, img, normalize=False)
    loss.backward()
    for x in (flow, disp):
        assert bool(torch.isfinite(x.grad).all()) and float(x.grad.abs().sum()) > 0


def test_smoothness_is_zero_for_a_constant_and_lower_at_image_edges():
    img = torch.zeros(1, 3, 16, 16)
    assert float(fmgeo.edge_aware_smoothness_loss(torch.full((1, 1, 16, 16), 2.0), img)) == 0.0
    step = torch.ones(1, 1, 16, 16)
    step[..., 8:] = 2.0
    edge = img.clone()
    edge[..., 8:] = 1.0  # an image edge where the disparity steps
    flat = fmgeo.edge_aware_smoothness_loss(step, img)
    gated = fmgeo.edge_aware_smoothness_loss(step, edge)
    assert float(gated) < 0.5 * float(flat)


def test_bad_shapes_are_value_errors():
    img = _image()
    with pytest.raises(ValueError, match="flow"):
        fmgeo.warp_by_flow(img, torch.zeros(2, 3, 24, 32))
    with pytest.raises(ValueError, match="same shape"):
        fmgeo.photometric_loss(img, img[..., :16])
    with pytest.raises(ValueError, match="alpha"):
        fmgeo.photometric_error(img, img, alpha=2.0)
