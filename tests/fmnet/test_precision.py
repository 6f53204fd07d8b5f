"""Mixed precision of the whole FMD: forward + backward under CPU bf16 autocast against float32, predict's
``precision`` argument, ``auto`` detection and its fp32 fallback, and ``optim.amp`` in the training loop."""

from __future__ import annotations

import logging

import pytest
import torch

import fmgeo
import fmnet.precision as precision
from fmnet.model import FMD
from tests.fmnet._pair import render_pair, tiny_config


@pytest.fixture(scope="module")
def pair():
    return render_pair(64, 96, num_targets=2)


def _loss(out, p):
    N = p.targets.shape[1]
    R_gt, t_gt = p.T_tgt_src[..., :3, :3], p.T_tgt_src[..., :3, 3]
    r_gt = fmgeo.matrix_to_axis_angle(R_gt.reshape(-1, 3, 3)).reshape(1, N, 3)
    out = {k: (v.float() if isinstance(v, torch.Tensor) else [x.float() for x in v]) for k, v in out.items()}
    return (fmgeo.flow_loss(out["flows"], p.flow, p.flow_valid)
            + fmgeo.motion_loss(out["rotations"], out["translations"], r_gt, t_gt)
            + fmgeo.scale_invariant_depth_loss(out["log_depths"], p.depth)
            + fmgeo.depth_gradient_loss(out["log_depths"], p.depth))


def _run(model, p, amp: bool, known: bool):
    model.zero_grad(set_to_none=True)
    T = p.T_tgt_src if known else None
    ctx = torch.autocast("cpu", dtype=torch.bfloat16) if amp else torch.autocast("cpu", enabled=False)
    with ctx:
        out = model(p.source, p.targets, p.K, T_tgt_src=T)
    loss = _loss(out, p)
    loss.backward()
    grads = torch.cat([q.grad.flatten() for q in model.parameters() if q.grad is not None])
    return out, loss.detach(), grads


def _shipped_like_config():
    """tiny_config with the shipped network's geometric settings: essential pose solver, 8 Sampson steps, the
    triangulation depth anchor."""
    import dataclasses

    c = tiny_config()
    return c.replace(flow=dataclasses.replace(c.flow, pose_solver="essential", pose_refine_steps=8),
                     depth=dataclasses.replace(c.depth, anchor="triangulation"))


@pytest.mark.parametrize("known,config", [(False, tiny_config), (True, tiny_config), (False, _shipped_like_config)])
def test_fmd_forward_backward_bf16_autocast_matches_float32(pair, known, config):
    torch.manual_seed(0)
    model = FMD(config()).train()
    out32, loss32, g32 = _run(model, pair, amp=False, known=known)
    out16, loss16, g16 = _run(model, pair, amp=True, known=known)
    # dtypes: the geometry outputs are float32
    assert out16["R"].dtype == torch.float32
    assert out16["flows"][-1].dtype == torch.float32  # regularised epipolar flow + residual
    # values: bf16 has 8 significant bits; the tiny random network amplifies little of it
    f32, f16 = out32["flows"][-1], out16["flows"][-1].float()
    assert (f16 - f32).abs().max() < 0.05 * f32.abs().max() + 0.05
    logr = (out16["depth"].detach().float().log() - out32["depth"].detach().log()).abs()
    assert float(logr.median()) < 0.03, f"median |log ratio| {float(logr.median()):.4f}"
    assert abs(float(loss16) - float(loss32)) < 0.03 * abs(float(loss32))
    # gradients: finite, every parameter reached, and pointing the same way as in float32
    assert g16.numel() == g32.numel() and bool(torch.isfinite(g16).all())
    cos = torch.nn.functional.cosine_similarity(g16, g32, dim=0)
    # the essential solve + 8 Gauss-Newton steps take the bf16-rounded flow (8 significant bits) through a
    # float64 solve: measured cosine 0.945 for that config, 0.95+ for the regression head
    bar = 0.9 if config is _shipped_like_config else 0.95
    assert float(cos) > bar, f"cosine of bf16 and fp32 gradients {float(cos):.3f}"


def test_predict_precision_argument(pair):
    torch.manual_seed(0)
    model = FMD(tiny_config()).eval()
    a = model.predict(pair.source, pair.targets, pair.K, precision="fp32")
    b = model.predict(pair.source, pair.targets, pair.K, precision="bf16")
    for name in ("depth", "R", "t", "flows", "T_tgt_src"):
        assert getattr(b, name).dtype == torch.float32, name
    assert float((b.depth.log() - a.depth.log()).abs().median()) < 0.03
    # default_precision = "auto": what "auto" resolves to on this machine, bit-identical
    c = model.predict(pair.source, pair.targets, pair.K)
    assert model.default_precision == "auto"
    same = a if precision.resolve_precision("auto", "cpu") == "fp32" else b
    assert torch.equal(c.depth, same.depth) and torch.equal(c.R, same.R)
    model.default_precision = "fp32"
    assert torch.equal(model.predict(pair.source, pair.targets, pair.K).depth, a.depth)
    with pytest.raises(ValueError, match="precision must be one of"):
        model.predict(pair.source, pair.targets, pair.K, precision="fp16")


def test_auto_keeps_a_float64_model_in_float64(pair, monkeypatch):
    torch.manual_seed(0)
    model = FMD(tiny_config()).double().eval()
    caps = dict(precision.cpu_capabilities())
    monkeypatch.setattr(precision, "cpu_capabilities", lambda: {**caps, "amx_bf16": True, "mkldnn_bf16": True})
    assert precision.resolve_precision("auto", "cpu") == "bf16"  # this "CPU" would run bf16 ...
    src, tgt, K = pair.source.double(), pair.targets.double(), pair.K.double()
    auto = model.predict(src, tgt, K)  # ... but not for a float64 model
    fp32 = model.predict(src, tgt, K, precision="fp32")
    assert auto.depth.dtype == torch.float64 and torch.equal(auto.depth, fp32.depth)


def test_auto_is_logged_once_at_info(monkeypatch, caplog):
    monkeypatch.setattr(precision, "_LOGGED", set())
    with caplog.at_level(logging.DEBUG, logger="fmnet.precision"):
        for _ in range(3):
            precision.resolve_precision("auto", "cpu")
    levels = [r.levelno for r in caplog.records if "precision auto" in r.getMessage()]
    assert levels == [logging.INFO, logging.DEBUG, logging.DEBUG]


def test_auto_falls_back_without_bf16_instructions(monkeypatch, caplog):
    monkeypatch.setattr(precision, "_LOGGED", set())
    caps = dict(precision.cpu_capabilities())
    monkeypatch.setattr(precision, "cpu_capabilities",
                        lambda: {**caps, "amx_bf16": False, "avx512_bf16": False, "mkldnn_bf16": True})
    with caplog.at_level(logging.INFO, logger="fmnet.precision"):
        assert precision.resolve_precision("auto", "cpu") == "fp32"
    assert "neither AMX nor AVX-512 bf16" in caplog.text
    # AVX-512-BF16 without AMX (AMD Zen 4) runs oneDNN's bf16 natively: measured faster than fp32
    monkeypatch.setattr(precision, "cpu_capabilities",
                        lambda: {**caps, "amx_bf16": False, "avx512_bf16": True, "mkldnn_bf16": True})
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="fmnet.precision"):
        assert precision.resolve_precision("auto", "cpu") == "bf16"
    assert "AVX-512-BF16" in caplog.text
    monkeypatch.setattr(precision, "cpu_capabilities",
                        lambda: {**caps, "amx_bf16": False, "avx512_bf16": True, "mkldnn_bf16": False})
    assert precision.resolve_precision("auto", "cpu") == "fp32"  # no oneDNN bf16: emulated whatever the flags
    monkeypatch.setattr(precision, "cpu_capabilities", lambda: {**caps, "amx_bf16": True, "mkldnn_bf16": True})
    assert precision.resolve_precision("auto", "cpu") == "bf16"
    assert precision.resolve_precision("fp32", "cpu") == "fp32"
    monkeypatch.setattr(precision, "cpu_capabilities", lambda: {**caps, "mkldnn_bf16": False})
    with caplog.at_level(logging.WARNING, logger="fmnet.precision"):
        assert precision.resolve_precision("bf16", "cpu") == "bf16"  # honoured, with a warning
    assert "emulated" in caplog.text


def test_cpu_capabilities_keys():
    caps = precision.cpu_capabilities()
    assert {"cpu", "avx512f", "avx512_bf16", "amx_bf16", "mkldnn_bf16", "threads"} <= set(caps)


def test_training_loop_autocast_on_cpu():
    from fmnet.train.config import TrainConfig
    from fmnet.train.loop import _autocast

    cfg = TrainConfig()
    cpu = torch.device("cpu")
    for amp, enabled in (("none", False), ("bf16", True), ("fp16", False)):
        c = cfg.__class__(**{**cfg.__dict__, "optim": cfg.optim.__class__(**{**cfg.optim.__dict__, "amp": amp})})
        with _autocast(c, cpu):
            assert torch.is_autocast_enabled("cpu") is enabled, amp
            if enabled:
                assert torch.get_autocast_dtype("cpu") == torch.bfloat16


def test_training_amp_auto_follows_the_hardware(monkeypatch, caplog):
    import dataclasses

    from fmnet.train import TrainConfig, resolve_amp
    from fmnet.train.loop import _autocast, _check_amp

    caps = dict(precision.cpu_capabilities())
    cpu = torch.device("cpu")
    cfg = TrainConfig()
    auto = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, amp="auto"))
    monkeypatch.setattr(precision, "cpu_capabilities",
                        lambda: {**caps, "amx_bf16": False, "avx512_bf16": False, "mkldnn_bf16": False})
    assert resolve_amp("auto", cpu) == "none"
    with _autocast(auto, cpu):
        assert not torch.is_autocast_enabled("cpu")
    with caplog.at_level(logging.INFO, logger="fmnet.train.loop"):
        _check_amp(auto, cpu)
    assert "'auto' on cpu: none" in caplog.text
    caplog.clear()
    bf16 = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, amp="bf16"))
    with caplog.at_level(logging.WARNING, logger="fmnet.train.loop"):
        _check_amp(bf16, cpu)
    assert "emulated" in caplog.text and "'auto'" in caplog.text
    monkeypatch.setattr(precision, "cpu_capabilities", lambda: {**caps, "amx_bf16": True, "mkldnn_bf16": True})
    assert resolve_amp("auto", cpu) == "bf16"
    with _autocast(auto, cpu):
        assert torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
    assert resolve_amp("fp16", cpu) == "none" and resolve_amp("none", cpu) == "none"
    assert resolve_amp("bf16", cpu) == "bf16"
