"""The self-supervised photometric + smoothness terms of the stage loss (off by default)."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import default_collate

from fmnet.train import AugmentSection, OptimSection, StageConfig, prepare_batch, stage_loss, step_generator
from fmnet.train.objective import self_supervised_terms
from tests.fmnet.train.standin import PlaneDataset
from tests.fmnet.train.test_objective import fake_output


@pytest.fixture(scope="module")
def prep():
    ds = PlaneDataset(num_views=2, length=2)
    batch = default_collate([ds[0], ds[1]])
    return prepare_batch(batch, StageConfig(name="flow"), OptimSection(known_pose_prob=0.0),
                         AugmentSection(enabled=False), step_generator(0, 0))


def test_off_by_default(prep):
    _, terms = stage_loss(fake_output(prep, noise=0.3), prep, "joint", OptimSection())
    assert set(terms) == {"flow", "motion", "depth", "gradient"}


@pytest.mark.parametrize("stage", ["flow", "depth", "joint"])
def test_terms_are_added_and_have_finite_gradients(prep, stage):
    out = fake_output(prep, noise=0.3)
    if stage != "flow":
        depth = torch.exp(torch.nn.functional.interpolate(out["log_depths"][-1].detach(), scale_factor=2.0))
        out["depth"] = depth.requires_grad_()
    optim = OptimSection(photometric_weight=1.0, smoothness_weight=0.1)
    loss, terms = stage_loss(out, prep, stage, optim)
    assert {"photometric", "smoothness"} <= set(terms) and terms["photometric"] > 0
    loss.backward()
    grads = [out["flows"][-1].grad] if stage in ("flow", "joint") else []
    grads += [out["depth"].grad] if stage != "flow" else []
    for g in grads:
        assert g is not None and bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0


def test_zero_for_a_perfect_warp(prep):
    p = dict(prep)
    p["targets"] = p["source"][:, None].clone()  # the target equals the source: zero flow warps it exactly
    out = fake_output(p)
    out["flows"] = [torch.zeros_like(f) for f in out["flows"]]
    terms = self_supervised_terms(out, p, "flow", OptimSection(photometric_weight=1.0, smoothness_weight=1.0))
    assert float(terms["photometric"]) == pytest.approx(0.0, abs=1e-6)
    assert float(terms["smoothness"]) == 0.0
    shifted = fake_output(p)
    shifted["flows"] = [torch.full_like(f, 2.0) for f in shifted["flows"]]
    worse = self_supervised_terms(shifted, p, "flow", OptimSection(photometric_weight=1.0))
    assert float(worse["photometric"]) > 0.05


def test_derotated_border_is_left_out(prep):
    out = fake_output(prep, noise=0.3)
    optim = OptimSection(photometric_weight=1.0)
    full = self_supervised_terms(out, prep, "flow", optim)["photometric"]
    p = dict(prep)
    content = torch.ones_like(prep["targets"][:, :, :1])
    p["target_content"] = content
    assert float(self_supervised_terms(out, p, "flow", optim)["photometric"].detach()) == pytest.approx(float(full.detach()))
    content = content.clone()
    content[..., :, : content.shape[-1] // 2] = 0  # the left half of the target is repeated border
    p["target_content"] = content
    half = self_supervised_terms(out, p, "flow", optim)["photometric"]
    assert bool(torch.isfinite(half)) and float(half.detach()) != pytest.approx(float(full.detach()))


def test_config_keys():
    from fmnet.train import ConfigError, config_from_dict

    cfg = config_from_dict({"optim": {"photometric_weight": 1.0, "smoothness_weight": 0.1}})
    assert (cfg.optim.photometric_weight, cfg.optim.smoothness_weight) == (1.0, 0.1)
    assert config_from_dict({}).optim.photometric_weight == 0.0
    with pytest.raises(ConfigError, match="photometric_weight"):
        config_from_dict({"optim": {"photometric_weight": -1.0}})
