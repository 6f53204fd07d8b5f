"""Overfit test: the small FMD learns one rendered pair (64x64, real geometry) with fmgeo's losses.

Flow EPE, rotation and translation errors and the depth loss must each fall well below their starting values,
which shows that the flow, motion and depth paths (and the gradient between them) train together.
"""

from __future__ import annotations

import pytest
import torch

import fmgeo
from fmnet.blocks import upsample_flow
from fmnet.config import FMDConfig
from fmnet.model import FMD
from tests.fmnet._pair import render_pair

STEPS = 25  # the ratios at 25 steps: epe 0.17, rot 0.03, trans 0.005, depth 0.32 (at 40: 0.10, 0.006, 0.003, 0.21)


def _errors(out, p, R_gt, t_gt):
    with torch.no_grad():
        flow = upsample_flow(out["flows"][-1][:, 0])
        return {
            "epe": fmgeo.flow_epe(flow, p.flow[:, 0], p.flow_valid[:, 0] > 0).mean().item(),
            "rot_deg": fmgeo.rotation_error_deg(out["R"][:, 0], R_gt).mean().item(),
            "trans_deg": fmgeo.translation_error_deg(out["t"][:, 0], t_gt).mean().item(),
            "depth_loss": fmgeo.scale_invariant_depth_loss(out["log_depths"], p.depth).item(),
        }


@pytest.mark.slow  # 25 training steps (about 6 s): make test-slow, run by CI
def test_overfit_one_rendered_pair():
    torch.manual_seed(0)
    p = render_pair(64, 64, num_targets=1, seed=0)
    R_gt, t_gt = p.T_tgt_src[:, 0, :3, :3], p.T_tgt_src[:, 0, :3, 3]
    r_gt = fmgeo.matrix_to_axis_angle(R_gt)[:, None]
    model = FMD(FMDConfig.small())
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    start = None
    for _ in range(STEPS):
        out = model(p.source, p.targets, p.K)
        if start is None:
            start = _errors(out, p, R_gt, t_gt)
        loss = (fmgeo.flow_loss(out["flows"], p.flow, p.flow_valid)
                + fmgeo.motion_loss(out["rotations"], out["translations"], r_gt, t_gt[:, None])
                + fmgeo.scale_invariant_depth_loss(out["log_depths"], p.depth)
                + fmgeo.depth_gradient_loss(out["log_depths"], p.depth))
        opt.zero_grad()
        loss.backward()
        opt.step()
    end = _errors(model(p.source, p.targets, p.K), p, R_gt, t_gt)
    ratios = {k: end[k] / start[k] for k in start}
    report = ", ".join(f"{k}: {start[k]:.3f} -> {end[k]:.3f}" for k in start)
    assert start["epe"] > 1.0 and start["trans_deg"] > 5.0, f"the task is too easy at the start: {report}"
    for k, limit in (("epe", 0.3), ("rot_deg", 0.5), ("trans_deg", 0.3), ("depth_loss", 0.5)):
        assert ratios[k] < limit, f"{k} fell only to {ratios[k]:.2f} of its start (limit {limit}): {report}"
