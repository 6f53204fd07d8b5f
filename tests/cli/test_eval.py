"""``fmd eval``: JSON shape and values on a couple of generated samples, markdown output, argument errors."""

from __future__ import annotations

import json

import pytest
import torch

from fmnet.cli import main
from fmnet.evaluate import METRICS


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from fmnet.config import FMDConfig
    from fmnet.model import FMD

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "fmd.pt"
    FMD(FMDConfig.small()).save(path)
    return path


class TestEvalCommand:
    def test_json_and_markdown(self, weights, tmp_path, capsys):
        js, md, per = tmp_path / "r.json", tmp_path / "r.md", tmp_path / "s.jsonl"
        rc = main(["eval", "--format", "synthetic", "--option", "seed=2000", "--size", "64x64", "--views", "2,3",
                   "--limit", "1", "--weights", str(weights), "--json", str(js), "--md", str(md), "--quiet",
                   "--samples", str(per)])
        assert rc == 0
        lines = [json.loads(x) for x in per.read_text().splitlines()]
        assert [(r["method"], r["views"]) for r in lines] == [("fmd", "2"), ("fmd", "3")]
        res = json.loads(js.read_text())
        assert list(res) == ["fmd"] and list(res["fmd"]) == ["2", "3"], res.keys()
        for views, e in res["fmd"].items():
            assert e["samples"] == 1 and e["failures"] == 0 and e["seconds_per_sample"] > 0
            for k in METRICS:
                assert {"median", "mean", "median_ci", "mean_ci"} <= set(e[k]), f"{views} views, {k}: {e[k]}"
            assert e["completeness"]["median"] == 1.0, "the network gives a depth at every pixel"
            assert e["penalized"]["penalty_deg"] == 180.0 and e["intersection"]["methods"] == ["fmd"]
            assert 0 <= e["rot_deg"]["median"] <= 180 and e["l1_rel"]["mean"] > 0 and e["epe"]["mean"] > 0, e
        printed = capsys.readouterr().out
        assert printed == md.read_text() and "| fmd | 3 |" in printed

    def test_forward_prior_and_working_size(self, tmp_path, monkeypatch):
        """``fmd-forward`` beside ``fmd`` in one run (the shipped network: essential pose heads), and
        ``--working-size none`` reaches the network methods' models."""
        import fmnet.cli._evalcommon as common
        from fmnet.model import FMD

        seen = {}
        orig = FMD.predict

        def spy(self, *a, **kw):
            seen.setdefault(kw.get("motion_prior"), set()).add(self.working_pixels)
            return orig(self, *a, **kw)

        monkeypatch.setattr(FMD, "predict", spy)
        js = tmp_path / "r.json"
        rc = main(["eval", "--format", "synthetic", "--option", "seed=2000", "--size", "96x64", "--views", "2",
                   "--limit", "1", "--method", "fmd,fmd-forward", "--working-size", "none", "--bootstrap", "0",
                   "--json", str(js), "--quiet"])
        assert rc == 0 and list(json.loads(js.read_text())) == ["fmd", "fmd-forward"]
        assert seen == {None: {None}, "forward": {None}}
        assert "fmd-forward" in common.METHODS
        with pytest.raises(ValueError, match="working-size"):
            common.build_methods(["fmd"], None, "cpu", working_size="half")

    @pytest.mark.parametrize("flag,expect", [(None, "tracks"), ("none", "none"), ("tracks", "tracks")])
    def test_pose_refine_reaches_the_models(self, tmp_path, monkeypatch, flag, expect):
        """``--pose-refine`` sets the network methods' ``default_pose_refine``; without it predict's default."""
        from fmnet.model import FMD

        seen = set()
        orig = FMD.predict

        def spy(self, *a, **kw):
            seen.add(self.default_pose_refine if kw.get("pose_refine") is None else kw["pose_refine"])
            return orig(self, *a, **kw)

        monkeypatch.setattr(FMD, "predict", spy)
        js = tmp_path / "r.json"
        args = ["eval", "--format", "synthetic", "--option", "seed=2000", "--size", "96x64", "--views", "2",
                "--limit", "1", "--method", "fmd", "--bootstrap", "0", "--json", str(js), "--quiet"]
        rc = main(args + (["--pose-refine", flag] if flag else []))
        assert rc == 0 and seen == {expect}

    def test_pose_refine_errors(self):
        import fmnet.cli._evalcommon as common

        with pytest.raises(ValueError, match="pose-refine"):
            common.build_methods(["fmd"], None, "cpu", pose_refine="klt")
        with pytest.raises(SystemExit):
            main(["eval", "--format", "synthetic", "--pose-refine", "klt"])

    def test_derotated_passes(self, tmp_path, derotate_calls):
        """``fmd-derotate``: ``FMD.predict(derotate=2)``, i.e. three predicts per sample."""
        calls = derotate_calls
        js = tmp_path / "r.json"
        rc = main(["eval", "--format", "synthetic", "--option", "seed=2000", "--size", "96x64", "--views", "2",
                   "--limit", "1", "--method", "fmd-derotate", "--bootstrap", "0", "--json", str(js), "--quiet"])
        assert rc == 0 and list(json.loads(js.read_text())) == ["fmd-derotate"]
        assert calls == [2, 0, 0, 0], calls

    @pytest.mark.parametrize("args, message", [
        (["--format", "tum"], "--data: the 'tum' format needs a dataset path"),
        (["--format", "tum", "--data", "/no/such"], "dataset not found"),
        (["--format", "synthetic", "--views", "1"], "--views"),
        (["--format", "synthetic", "--method", "deepmvs"], "unknown"),
        (["--format", "synthetic", "--size", "64"], "--size"),
        (["--format", "synthetic", "--bootstrap", "-1"], "--bootstrap must be >= 0"),
    ])
    def test_errors(self, weights, caplog, args, message):
        assert main(["eval", "--weights", str(weights), "--quiet", *args]) == 2
        assert message in caplog.text, caplog.text
