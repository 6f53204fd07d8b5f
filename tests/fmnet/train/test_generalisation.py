"""Training features of the generalisation work: the CPU budget, extra validation sets, partial warm starts."""

from __future__ import annotations

import copy
import csv

import pytest
import torch

import fmnet
from fmnet.train import ConfigError, config_from_dict, load_checkpoint, train
from fmnet.train.loop import model_from_config, warm_start
from tests.fmnet._pair import render_pair, tiny_config
from tests.fmnet.train.standin import TINY, patch_build_dataset


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


class TestBudget:
    def test_stops_at_the_budget_and_resumes(self, tmp_path, monkeypatch, one_thread):
        patch_build_dataset(monkeypatch)
        d = copy.deepcopy(TINY)
        d["stages"] = [{"name": "flow", "steps": 10_000}]
        d["budget_minutes"] = 0.02  # 1.2 CPU-seconds
        res = train(config_from_dict(d), tmp_path, quiet=True)
        assert 1 <= res.step < 10_000
        ck = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
        assert ck["cpu_seconds"] >= 1.2 and ck["done"] is False
        assert (tmp_path / "checkpoints" / "best.pt").is_file()  # validated before stopping
        d["budget_minutes"] = 0.04
        res2 = train(config_from_dict(d), tmp_path, resume=True, quiet=True)
        ck2 = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
        assert res2.step > res.step and ck2["cpu_seconds"] >= 2.4

    def test_bad_budget(self):
        with pytest.raises(ConfigError, match="budget_minutes"):
            config_from_dict({"budget_minutes": -1})


class TestExtraValidation:
    def test_extra_sets_logged_separately(self, tmp_path, monkeypatch, one_thread):
        patch_build_dataset(monkeypatch)
        d = copy.deepcopy(TINY)
        d["val"]["extra"] = [{"name": "real-a", "format": "synthetic", "samples": 2, "options": {"seed": 9}}]
        train(config_from_dict(d), tmp_path, quiet=True)
        main, extra = _rows(tmp_path / "val.csv"), _rows(tmp_path / "val_real-a.csv")
        assert len(main) == len(extra) == 2  # one row per stage end
        assert [r["step"] for r in main] == [r["step"] for r in extra]

    @pytest.mark.parametrize("entry,match", [({"name": "a b", "format": "synthetic"}, "name"),
                                             ({"name": "a", "format": "nope"}, "format"),
                                             ({"name": "a", "format": "tum", "extra": 1}, "unknown keys"),
                                             ({"name": "a", "format": "tum", "samples": 0}, "samples")])
    def test_bad_entries(self, entry, match):
        with pytest.raises(ConfigError, match=match):
            config_from_dict({"val": {"extra": [entry]}})


class TestWarmStart:
    def test_grown_inputs_keep_the_old_function(self, tmp_path):
        """An anchored depth net warm-started from a plain one computes the old encoder's first layer exactly
        (new input channels start at zero) and keeps every same-shape tensor."""
        torch.manual_seed(0)
        old = fmnet.FMD(tiny_config())
        new = fmnet.FMD(tiny_config().replace(depth=tiny_config().depth.__class__(
            **{**tiny_config().depth.__dict__, "anchor": "triangulation"})))
        rep = warm_start(new, old.state_dict())
        assert rep["grown"] == ["depth_net.encoder.stages.0.0.0.weight"]
        w_old = old.state_dict()["depth_net.encoder.stages.0.0.0.weight"]
        w_new = new.state_dict()["depth_net.encoder.stages.0.0.0.weight"]
        assert torch.equal(w_new[:, :w_old.shape[1]], w_old) and float(w_new[:, w_old.shape[1]:].abs().max()) == 0
        p = render_pair(64, 64)
        a, b = old.eval()(p.source, p.targets, p.K, stage="flow"), new.eval()(p.source, p.targets, p.K, stage="flow")
        assert torch.equal(a["flows"][-1], b["flows"][-1])

    def test_model_from_config_partial(self, tmp_path):
        path = fmnet.FMD(fmnet.FMDConfig.small()).save(tmp_path / "plain.pt")
        cfg = config_from_dict({"model": {"init": str(path), "init_partial": True, "pose_solver": "essential",
                                          "depth_anchor": "triangulation"}})
        m = model_from_config(cfg)
        assert m.config.flow.pose_solver == "essential" and m.config.depth.anchor == "triangulation"
        for head in m.depth_net.decoder.predict.values():  # residual outputs start at zero
            assert all(float(q.detach().abs().max()) == 0 for q in head.parameters())
        with pytest.raises(Exception):
            model_from_config(config_from_dict({"model": {"init": str(path), "pose_solver": "essential"}}))
