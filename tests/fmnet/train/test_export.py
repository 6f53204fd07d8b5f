"""Loading any checkpoint kind as an FMD, and file hashes (the export itself: tests/cli/test_train.py)."""

from __future__ import annotations

import hashlib

import pytest
import torch

from fmnet.config import FMDConfig
from fmnet.model import FMD
from fmnet.train import atomic_torch_save, average_weights, load_any_model, sha256_of
from fmnet.train.checkpoint import CHECKPOINT_VERSION


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return FMD(FMDConfig.small())


class TestLoadAnyModel:
    def test_save_file_training_checkpoint_and_run_folder(self, tmp_path, model):
        model.save(tmp_path / "m.pt")
        atomic_torch_save({"kind": "fmd-train", "version": CHECKPOINT_VERSION, "model": model.state_dict(),
                           "model_config": model.config.to_dict()}, tmp_path / "run" / "checkpoints" / "last.pt")
        ref = next(iter(model.state_dict().values()))
        for path in (tmp_path / "m.pt", tmp_path / "run" / "checkpoints" / "last.pt", tmp_path / "run"):
            m = load_any_model(path)
            assert not m.training and torch.equal(next(iter(m.state_dict().values())), ref), path

    def test_missing(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="no checkpoint"):
            load_any_model(tmp_path / "none.pt")


class TestSha256Of:
    def test_matches_hashlib(self, tmp_path):
        p = tmp_path / "f.bin"
        p.write_bytes(b"fmd" * 1000)
        assert sha256_of(p) == hashlib.sha256(b"fmd" * 1000).hexdigest()


class TestAverageWeights:
    def test_uniform_average_and_record(self, tmp_path, model):
        torch.manual_seed(1)
        other = FMD(FMDConfig.small())
        model.save(tmp_path / "a.pt")
        other.save(tmp_path / "b.pt")
        dest = average_weights([tmp_path / "a.pt", tmp_path / "b.pt"], tmp_path / "avg.pt", command="test")
        avg = load_any_model(dest).state_dict()
        a, b = model.state_dict(), other.state_dict()
        k = next(k for k, v in a.items() if v.is_floating_point() and not torch.equal(v, b[k]))
        # stored in float16, like the shipped weights
        torch.testing.assert_close(avg[k], ((a[k].double() + b[k].double()) / 2).half().float())
        import json
        rec = json.loads(dest.with_suffix(".json").read_text())
        assert rec["source_checkpoint"] == "average" and len(rec["averaged"]) == 2
        assert rec["sha256"] == sha256_of(dest) and rec["averaged"][0]["sha256"] == sha256_of(tmp_path / "a.pt")

    def test_one_file_is_itself(self, tmp_path, model):
        model.save(tmp_path / "a.pt", half=True)
        avg = load_any_model(average_weights([tmp_path / "a.pt"], tmp_path / "avg.pt")).state_dict()
        ref = load_any_model(tmp_path / "a.pt").state_dict()
        assert all(torch.equal(avg[k], ref[k]) for k in ref)

    def test_refuses_other_configurations_and_nothing(self, tmp_path, model):
        model.save(tmp_path / "a.pt")
        import dataclasses
        small = FMDConfig.small()
        FMD(small.replace(flow=dataclasses.replace(small.flow, pose_feature_channels=8))).save(tmp_path / "b.pt")
        with pytest.raises(ValueError, match="another network configuration"):
            average_weights([tmp_path / "a.pt", tmp_path / "b.pt"], tmp_path / "avg.pt")
        with pytest.raises(ValueError, match="at least one"):
            average_weights([], tmp_path / "avg.pt")
        assert not (tmp_path / "avg.pt").exists()
