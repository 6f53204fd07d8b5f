"""Loading any checkpoint kind as an FMD, and file hashes (the export itself: tests/cli/test_train.py)."""

from __future__ import annotations

import hashlib

import pytest
import torch

from fmnet.config import FMDConfig
from fmnet.model import FMD
from fmnet.train import atomic_torch_save, load_any_model, sha256_of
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
