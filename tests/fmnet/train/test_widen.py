"""fmnet.train.widen: a wider epipolar search that starts as the narrower network."""

from __future__ import annotations

import dataclasses
import logging

import pytest
import torch

import fmnet
from fmnet.train import config_from_dict, model_from_config, sample_index_map, widen_search_state
from fmnet.train.config import ConfigError
from tests.fmnet._pair import render_pair, tiny_config


def _wider(cfg: fmnet.FMDConfig, h_max=None, v_max=None) -> fmnet.FMDConfig:
    return cfg.replace(flow=dataclasses.replace(cfg.flow, h_max=h_max or cfg.flow.h_max, v_max=v_max or cfg.flow.v_max))


class TestSampleIndexMap:
    def test_same_lattice_is_identity(self):
        assert torch.equal(sample_index_map(4, 2, 4, 2), torch.arange(45))

    def test_offsets_kept(self):
        """Each old sample (a, b) lands where the wider lattice has the same (a, b) (fmgeo's h-major order)."""
        old = fmnet.train.widen.sample_index_map(2, 1, 3, 4)
        a_old, b_old = torch.meshgrid(torch.arange(-2, 3), torch.arange(-1, 2), indexing="ij")
        a_new, b_new = torch.meshgrid(torch.arange(-3, 4), torch.arange(-4, 5), indexing="ij")
        assert torch.equal(a_new.reshape(-1)[old], a_old.reshape(-1))
        assert torch.equal(b_new.reshape(-1)[old], b_old.reshape(-1))
        assert len(set(old.tolist())) == old.numel()

    def test_narrowing_raises(self):
        with pytest.raises(ValueError, match="only be widened"):
            sample_index_map(4, 2, 4, 1)


@pytest.mark.parametrize("solver", ["essential", "regression"])
def test_widened_network_computes_the_same(solver):
    """A network widened at levels 2 and 1 (across and along the lines) gives the narrow one's flows, poses and
    depth (float64; the new samples' weights are zero), on a rendered pair it was not built from."""
    torch.manual_seed(0)
    cfg = tiny_config()
    cfg = cfg.replace(flow=dataclasses.replace(cfg.flow, pose_solver=solver,
                                               pose_refine_steps=2 if solver == "essential" else 0))
    narrow = fmnet.FMD(cfg).double().eval()
    with torch.no_grad():  # the fresh output layers are small: make every weight matter
        for p in narrow.parameters():
            p.add_(0.05 * torch.randn_like(p))
    wide_cfg = _wider(cfg, h_max=(4, 4, 4, 5, 4), v_max=(4, 4, 4, 3, 2))
    wide = fmnet.FMD(wide_cfg).double().eval()
    wide.load_state_dict(widen_search_state(narrow.state_dict(), cfg, wide_cfg), strict=True)
    assert wide.flow_motion.cost_channels(1) == 9 * 5 and narrow.flow_motion.cost_channels(1) == 7 * 3
    pair = render_pair(64, 96, num_targets=2, seed=3, dtype=torch.float64)
    with torch.no_grad():
        a = narrow(pair.source, pair.targets, pair.K)
        b = wide(pair.source, pair.targets, pair.K)
    for fa, fb in zip(a["flows"], b["flows"]):
        torch.testing.assert_close(fb, fa, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(b["R"], a["R"], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(b["t"], a["t"], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(b["depth"], a["depth"], rtol=1e-9, atol=1e-9)


def test_widened_network_is_not_a_copy():
    """The widened weights are new tensors: training them leaves the narrow state_dict as it was; and the new
    samples' weights receive gradients (so training can use them)."""
    cfg = tiny_config()
    narrow = fmnet.FMD(cfg)
    state = {k: v.clone() for k, v in narrow.state_dict().items()}
    wide_cfg = _wider(cfg, v_max=(4, 4, 4, 3, 2))
    wide = fmnet.FMD(wide_cfg)
    wide.load_state_dict(widen_search_state(narrow.state_dict(), cfg, wide_cfg), strict=True)
    pair = render_pair(64, 64, seed=1)
    out = wide(pair.source, pair.targets, pair.K)
    out["flows"][-1].square().mean().backward()
    w = wide.flow_motion.estimators["1"].dense.layers[0][0].weight
    new = torch.ones(w.shape[1], dtype=torch.bool)
    new[sample_index_map(3, 1, 3, 2)] = False
    new[5 * 7:] = False  # the features, flow and up-features after the cost samples
    assert w.grad[:, new].abs().sum() > 0
    for k, v in narrow.state_dict().items():
        assert torch.equal(v, state[k]), k


@pytest.mark.parametrize("change", [dict(window_radius=3), dict(pyramid_channels=(4, 4, 8, 8, 16))])
def test_other_differences_raise(change):
    cfg = tiny_config()
    other = _wider(cfg, v_max=(4, 4, 4, 3, 2))
    other = other.replace(flow=dataclasses.replace(other.flow, **change))
    with pytest.raises(ValueError, match="only in flow.h_max / flow.v_max"):
        widen_search_state(fmnet.FMD(cfg).state_dict(), cfg, other)


def test_level_without_epipolar_search_raises():
    cfg = tiny_config()
    with pytest.raises(ValueError, match="level 3 has no epipolar search"):
        widen_search_state(fmnet.FMD(cfg).state_dict(), cfg, _wider(cfg, v_max=(4, 4, 5, 2, 1)))


class TestTrainConfig:
    def test_v_max_from_init(self, tmp_path, caplog):
        """``model.v_max`` wider than the init checkpoint's: the run's network starts as the checkpoint's."""
        base = {"pose_solver": "essential", "depth_anchor": "triangulation", "pose_refine_steps": 2}
        path = tmp_path / "init.pt"
        torch.manual_seed(0)
        narrow = model_from_config(config_from_dict({"model": base}))
        narrow.save(path)
        with caplog.at_level(logging.INFO, logger="fmnet.train.widen"):
            wide = model_from_config(config_from_dict({"model": {**base, "init": str(path),
                                                                 "v_max": [4, 4, 4, 4, 3]}}))
        assert wide.config.flow.v_max == (4, 4, 4, 4, 3) and "45 cost samples -> 81" in caplog.text
        pair = render_pair(64, 64, seed=2)
        with torch.no_grad():
            a, b = narrow.eval()(pair.source, pair.targets, pair.K), wide.eval()(pair.source, pair.targets, pair.K)
        torch.testing.assert_close(b["flows"][-1], a["flows"][-1], rtol=1e-4, atol=1e-4)

    def test_default_is_the_preset(self):
        assert model_from_config(config_from_dict({})).config.flow.v_max == fmnet.FMDConfig.small().flow.v_max

    @pytest.mark.parametrize("bad", [[4, 4, 4, 2], [4, 4, 4, 2, -1], [4, 4, 4, 2, 1.5], [4, 4, 4, 2, True]])
    def test_bad_ranges(self, bad):
        with pytest.raises(ConfigError, match="model.v_max"):
            config_from_dict({"model": {"v_max": bad}})


def test_v_max_from_a_training_checkpoint(tmp_path):
    """``model.init`` naming a training checkpoint (``kind = "fmd-train"``) of the narrower network widens it too."""
    from fmnet.train.checkpoint import atomic_torch_save

    base = {"pose_solver": "essential", "depth_anchor": "triangulation", "pose_refine_steps": 2}
    torch.manual_seed(1)
    narrow = model_from_config(config_from_dict({"model": base}))
    path = tmp_path / "last.pt"
    atomic_torch_save({"kind": "fmd-train", "model": narrow.state_dict(), "model_config": narrow.config.to_dict()},
                      path)
    wide = model_from_config(config_from_dict({"model": {**base, "init": str(path), "v_max": [4, 4, 4, 3, 2]}}))
    pair = render_pair(64, 64, seed=4)
    with torch.no_grad():
        a, b = narrow.eval()(pair.source, pair.targets, pair.K), wide.eval()(pair.source, pair.targets, pair.K)
    torch.testing.assert_close(b["flows"][-1], a["flows"][-1], rtol=1e-4, atol=1e-4)
