"""FMD.predict's depth scale from the triangulation of its own flow (fmnet.model.triangulation_scale)."""

import pytest
import torch

import fmgeo
import fmnet
from fmnet.model import triangulation_scale


def _scene(B=2, H=24, W=32):
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.01, -0.02, 0.0], [0.0, 0.03, 0.01]], dtype=torch.float64))
    t = torch.tensor([[0.3, 0.0, 0.05], [-0.2, 0.1, 0.0]], dtype=torch.float64)
    R, t = R[:B], t[:B]
    yy, xx = torch.meshgrid(torch.linspace(0, 1, H, dtype=torch.float64), torch.linspace(0, 1, W, dtype=torch.float64),
                            indexing="ij")
    depth = (3.0 + xx + yy)[None, None].expand(B, 1, H, W).contiguous()
    flow = fmgeo.rigid_flow(depth, K, R, t)
    return depth, flow[:, None], K, R[:, None], t[:, None]


def test_recovers_the_geometric_scale():
    depth, flows, K, R, t = _scene()
    biased = depth * torch.tensor([2.7, 0.4], dtype=torch.float64)[:, None, None, None]
    s = triangulation_scale(biased, flows, K, R, t)
    assert torch.allclose(s, torch.tensor([1 / 2.7, 1 / 0.4], dtype=torch.float64), rtol=1e-6)
    assert torch.allclose(biased * s[:, None, None, None], depth, rtol=1e-6)


def test_no_parallax_keeps_the_depth():
    depth, flows, K, R, t = _scene()
    s = triangulation_scale(depth * 5, torch.zeros_like(flows), K, R, torch.zeros_like(t))
    assert torch.equal(s, torch.ones(2, dtype=torch.float64))


def test_first_valid_target_is_the_reference():
    depth, flows, K, R, t = _scene(B=1)
    flows2, R2, t2 = torch.cat([torch.zeros_like(flows), flows], 1), torch.cat([R, R], 1), torch.cat([t * 0, t], 1)
    s = triangulation_scale(depth * 3, flows2, K, R2, t2, view_mask=torch.tensor([[False, True]]))
    assert torch.allclose(s, torch.tensor([1 / 3.0], dtype=torch.float64), rtol=1e-6)


def test_predict_depth_scale_option():
    torch.manual_seed(0)
    m = fmnet.FMD(fmnet.FMDConfig.small())
    src, tgt = torch.rand(1, 3, 32, 64), torch.rand(1, 1, 3, 32, 64)
    K = torch.tensor([[[40.0, 0, 32], [0, 40, 16], [0, 0, 1]]])
    with pytest.raises(ValueError, match="depth_scale"):
        m.predict(src, tgt, K, depth_scale="metric")
    a = m.predict(src, tgt, K, depth_scale="network")
    b = m.predict(src, tgt, K)
    ratio = b.depth / a.depth
    assert torch.isfinite(b.depth).all() and torch.allclose(ratio, ratio.flatten()[0].expand_as(ratio), rtol=1e-4)


def test_shared_triangulation_gives_the_same_scale():
    from fmnet.model import MIN_PARALLAX_DEG, _triangulate_targets, parallax_validity

    depth, flows, K, R, t = _scene()
    flows2, R2, t2 = torch.cat([torch.zeros_like(flows), flows], 1), torch.cat([R, R], 1), torch.cat([t * 0, t], 1)
    mask = torch.tensor([[False, True], [True, True]])
    biased = depth * torch.tensor([2.7, 0.4], dtype=torch.float64)[:, None, None, None]
    for f, r, tt, m in ((flows, R, t, None), (flows2, R2, t2, mask)):
        tri = _triangulate_targets(f, K, r, tt, MIN_PARALLAX_DEG)
        assert torch.allclose(triangulation_scale(biased, f, K, r, tt, m, triangulated=tri),
                              triangulation_scale(biased, f, K, r, tt, m), rtol=1e-9)
        for a, b in zip(parallax_validity(f, K, r, tt, m, triangulated=tri), parallax_validity(f, K, r, tt, m)):
            assert torch.equal(a, b)
    # the pixels are selected by the scale's own threshold: none qualify at 60 deg, so the depth keeps its scale
    tri = _triangulate_targets(flows, K, R, t, MIN_PARALLAX_DEG)
    assert torch.equal(triangulation_scale(biased, flows, K, R, t, min_parallax_deg=60.0, triangulated=tri),
                       torch.ones(2, dtype=torch.float64))
