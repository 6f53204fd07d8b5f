"""CUDA checks (``pytest -m cuda``; skipped without a GPU; bench/gpu_session.sh runs them on the device machine):
fmgeo's cost volumes and FMD.predict on the GPU against the CPU, and AMP (bf16, fp16 + GradScaler) training
steps with finite gradients."""

from __future__ import annotations

import pytest
import torch

import fmgeo
from fmnet.model import FMD
from tests.fmnet._pair import render_pair, tiny_config

CUDA = torch.device("cuda")  # the device under test; tensors and modules move with .to(CUDA)

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")]


def test_cost_volumes_match_cpu():
    g = torch.Generator().manual_seed(0)
    f_src, f_tgt = torch.randn(2, 16, 24, 32, generator=g), torch.randn(2, 16, 24, 32, generator=g)
    flow = 2 * torch.randn(2, 2, 24, 32, generator=g)
    K = torch.tensor([[[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]]).expand(2, 3, 3)
    F = fmgeo.fundamental_from_pose(K, K, torch.eye(3).expand(2, 3, 3), torch.tensor([[1.0, 0.1, 0.0]] * 2))
    cpu = fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, 3, 1)
    gpu = fmgeo.epipolar_cost_volume(f_src.to(CUDA), f_tgt.to(CUDA), flow.to(CUDA), F.to(CUDA), 3, 1)
    assert (gpu.cpu() - cpu).abs().max() < 1e-4
    with torch.autocast("cuda", dtype=torch.float16):
        half = fmgeo.window_cost_volume(f_src.to(CUDA).half(), f_tgt.to(CUDA), flow.to(CUDA), 2)
    assert half.dtype == torch.float16 and bool(torch.isfinite(half).all())


def test_predict_matches_cpu_and_amp_is_close():
    torch.manual_seed(0)
    p = render_pair(64, 96, num_targets=2)
    model = FMD(tiny_config()).eval()
    ref = model.predict(p.source, p.targets, p.K)
    model = model.to(CUDA)
    out = model.predict(p.source.to(CUDA), p.targets.to(CUDA), p.K.to(CUDA))
    assert (out.depth.cpu().log() - ref.depth.log()).abs().max() < 1e-3
    for precision in ("bf16", "auto"):
        amp = model.predict(p.source.to(CUDA), p.targets.to(CUDA), p.K.to(CUDA), precision=precision)
        assert amp.depth.dtype == torch.float32
        assert float((amp.depth.cpu().log() - ref.depth.log()).abs().median()) < 0.03


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_amp_training_step(dtype):
    torch.manual_seed(0)
    p = render_pair(64, 96, num_targets=1)
    model = FMD(tiny_config()).to(CUDA).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    scaler = torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)
    with torch.autocast("cuda", dtype=dtype):
        out = model(p.source.to(CUDA), p.targets.to(CUDA), p.K.to(CUDA))
    out = {k: (v.float() if isinstance(v, torch.Tensor) else [x.float() for x in v]) for k, v in out.items()}
    loss = (fmgeo.flow_loss(out["flows"], p.flow.to(CUDA), p.flow_valid.to(CUDA))
            + fmgeo.scale_invariant_depth_loss(out["log_depths"], p.depth.to(CUDA)))
    scaler.scale(loss).backward()
    scaler.unscale_(opt)
    grads = [q.grad for q in model.parameters() if q.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)
    scaler.step(opt)
    scaler.update()
