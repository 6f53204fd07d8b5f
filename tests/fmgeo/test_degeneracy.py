"""Degenerate two-view geometry: a plane and a pure rotation are flagged with the pose, a general scene is not."""

from __future__ import annotations

import pytest
import torch

import fmgeo

DT = torch.float64
H, W = 64, 80
K = torch.tensor([[[64.0, 0.0, 39.5], [0.0, 64.0, 31.5], [0.0, 0.0, 1.0]]], dtype=DT)
R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, 0.05, 0.0]], dtype=DT))
T = torch.tensor([[1.0, 0.0, 0.0]], dtype=DT)


def _depth(kind: str) -> torch.Tensor:
    u = torch.linspace(-1, 1, W, dtype=DT)[None, None, None, :]
    v = torch.linspace(-1, 1, H, dtype=DT)[None, None, :, None]
    if kind == "wall":  # fronto-parallel plane
        return torch.full((1, 1, H, W), 5.0, dtype=DT)
    if kind == "tilted":  # a plane n . X = d seen at an angle: 1/z is affine in the pixel
        return (5.0 / (1.0 + 0.3 * u)).expand(1, 1, H, W)
    return (3.0 + 5.0 * u * u + (v * 3).sin() * u.cos()).expand(1, 1, H, W).contiguous()  # curved, 2-8


@pytest.mark.parametrize("noise", [0.0, 0.5])
@pytest.mark.parametrize("scene", ["wall", "tilted"])
def test_plane_is_flagged_planar(scene, noise):
    torch.manual_seed(0)
    flow = fmgeo.rigid_flow(_depth(scene), K, R, T)
    flow = flow + noise * torch.randn_like(flow)
    R_est, t_est, info = fmgeo.pose_from_flow(flow, K, return_degeneracy=True)
    assert info.kind == ["planar"] and info.degenerate.tolist() == [True], (info, noise)
    assert float(info.homography_ratio[0]) >= fmgeo.DEGENERACY_MAX_RATIO


@pytest.mark.parametrize("noise", [0.0, 0.5, 1.5])
def test_pure_rotation_is_flagged_rotation(noise):
    torch.manual_seed(1)
    flow = fmgeo.rigid_flow(_depth("curved"), K, R, torch.zeros_like(T))
    flow = flow + noise * torch.randn_like(flow)
    _, _, info = fmgeo.pose_from_flow(flow, K, return_degeneracy=True)
    assert info.kind == ["rotation"] and bool(info.degenerate[0]), (info, noise)


def test_far_scene_is_flagged_rotation():
    flow = fmgeo.rigid_flow(_depth("curved") * 200, K, R, T)  # 0.3 px of parallax at most
    assert fmgeo.pose_from_flow(flow, K, return_degeneracy=True)[2].kind == ["rotation"]


@pytest.mark.parametrize("noise", [0.0, 0.5, 1.5])
def test_general_scene_is_not_degenerate_and_pose_is_right(noise):
    torch.manual_seed(2)
    flow = fmgeo.rigid_flow(_depth("curved"), K, R, T)
    flow = flow + noise * torch.randn_like(flow)
    R_est, t_est, info = fmgeo.pose_from_flow(flow, K, return_degeneracy=True)
    assert info.kind == ["none"] and not bool(info.degenerate[0]), (info, noise)
    assert float(info.homography_ratio[0]) < 0.6 and float(info.essential_inliers[0]) > 0.9
    assert float(fmgeo.translation_error_deg(t_est, T)) < 3.0


def test_batch_mixes_kinds_and_default_return_is_unchanged():
    flows = torch.cat([fmgeo.rigid_flow(_depth("curved"), K, R, T), fmgeo.rigid_flow(_depth("wall"), K, R, T),
                       fmgeo.rigid_flow(_depth("curved"), K, R, torch.zeros_like(T))])
    Ks = K.expand(3, 3, 3)
    out = fmgeo.pose_from_flow(flows, Ks)
    assert len(out) == 2, "existing callers get (R, t)"
    R_est, t_est, info = fmgeo.pose_from_flow(flows, Ks, return_degeneracy=True)
    assert torch.equal(R_est, out[0]) and torch.equal(t_est, out[1])
    assert info.kind == ["none", "planar", "rotation"] and info.degenerate.tolist() == [False, True, True]


def test_nothing_fits_is_not_called_degenerate():
    torch.manual_seed(3)
    flow = 20 * torch.randn(1, 2, H, W, dtype=DT)  # unrelated images: no model explains the flow
    info = fmgeo.degeneracy_from_flow(flow, K, R, T)
    assert info.kind == ["none"] and not bool(info.degenerate[0]) and float(info.homography_ratio[0]) < 0.5


def test_homography_of_a_plane_is_exact():
    flow = fmgeo.rigid_flow(_depth("tilted"), K, R, T)
    grid = fmgeo.pixel_grid(H, W, dtype=DT).flatten(2)[0]
    Kinv = torch.linalg.inv(K[0])
    x1 = (Kinv @ torch.cat([grid, torch.ones(1, H * W, dtype=DT)]))[:2].T[None]
    x2 = (Kinv @ torch.cat([grid + flow.flatten(2)[0], torch.ones(1, H * W, dtype=DT)]))[:2].T[None]
    Hm = fmgeo.homography_from_correspondences(x1, x2)
    assert float(fmgeo.homography_transfer_error(x1, x2, Hm).max()) * 64 < 1e-6


def test_bad_input_is_refused():
    flow = torch.zeros(1, 2, H, W, dtype=DT)
    with pytest.raises(ValueError, match="flow must be"):
        fmgeo.degeneracy_from_flow(flow[0], K, R, T)
    with pytest.raises(ValueError, match="K must be"):
        fmgeo.degeneracy_from_flow(flow, K[0], R, T)
    with pytest.raises(ValueError, match="t must be"):
        fmgeo.two_view_degeneracy(torch.zeros(1, 10, 2), torch.zeros(1, 10, 2), R, T[0])
    with pytest.raises(ValueError, match="at least 4"):
        fmgeo.homography_from_correspondences(torch.zeros(1, 3, 2), torch.zeros(1, 3, 2))
    with pytest.raises(ValueError, match="threshold_px"):
        fmgeo.degeneracy_from_flow(flow, K, R, T, threshold_px=0.0)


def test_api_fmgeo_examples_print_what_the_doc_says(tmp_path):
    """docs/api_fmgeo.md's examples run in order, and the pose example is no longer a degenerate plane."""
    import re
    import runpy
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "api_fmgeo.md").read_text()
    script = tmp_path / "api_fmgeo_examples.py"
    script.write_text("\n".join(re.findall(r"```python\n(.*?)```", text, flags=re.S)))
    ns = runpy.run_path(str(script))
    rot = float(fmgeo.rotation_error_deg(ns["R_est"], ns["R"]))
    trans = float(fmgeo.translation_error_deg(ns["t_est"], ns["t"]))
    assert rot < 1e-3 and trans < 1e-3, f"the documented pose is {rot:.3g} / {trans:.3g} deg off"
    assert ns["info"].kind == ["planar"]
    assert abs(float(fmgeo.rotation_error_deg(ns["R_w"], ns["R"])) - 11.357) < 0.01
    assert abs(float(fmgeo.flow_epe(ns["noisy"], ns["flow"])) - 1.258) < 1e-3
    assert abs(float(ns["d"][0, 0, 64, 80]) - 4.0002) < 1e-3
    assert abs(float(ns["u"].rotation_sigma_deg) - 0.0567) < 1e-4
    assert abs(float(ns["u"].translation_sigma_deg) - 0.1443) < 1e-4
