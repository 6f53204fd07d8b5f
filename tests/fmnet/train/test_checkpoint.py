"""Training checkpoints: atomic writes, weights_only loading, RNG state round trip, prefix stripping."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from fmnet.train import (atomic_torch_save, capture_rng_state, latest_checkpoint, load_checkpoint,
                         restore_rng_state, strip_module_prefix)
from fmnet.train.checkpoint import CHECKPOINT_VERSION


class TestAtomicTorchSave:
    def test_writes_and_leaves_no_temp(self, tmp_path):
        path = atomic_torch_save({"kind": "fmd-train", "version": CHECKPOINT_VERSION, "model": {}}, tmp_path / "a" /
                                 "last.pt")
        assert path.is_file() and [p.name for p in path.parent.iterdir()] == ["last.pt"]
        assert load_checkpoint(path)["kind"] == "fmd-train"

    def test_failed_write_keeps_old_file(self, tmp_path):
        path = tmp_path / "last.pt"
        atomic_torch_save({"kind": "fmd-train", "version": CHECKPOINT_VERSION, "model": {"w": torch.ones(1)}}, path)
        with pytest.raises(Exception):
            atomic_torch_save({"bad": lambda: 0}, path)  # lambdas cannot be pickled
        assert torch.equal(load_checkpoint(path)["model"]["w"], torch.ones(1)), "old checkpoint was damaged"
        assert [p.name for p in tmp_path.iterdir()] == ["last.pt"], "a temporary file was left behind"


class TestLoadCheckpoint:
    def test_missing(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="not found"):
            load_checkpoint(tmp_path / "x.pt")

    def test_not_a_training_checkpoint(self, tmp_path):
        torch.save({"state_dict": {}}, tmp_path / "m.pt")
        with pytest.raises(ValueError, match="not an fmd training checkpoint"):
            load_checkpoint(tmp_path / "m.pt")

    def test_latest(self, tmp_path):
        assert latest_checkpoint(tmp_path) is None
        atomic_torch_save({"kind": "fmd-train"}, tmp_path / "checkpoints" / "last.pt")
        assert latest_checkpoint(tmp_path) == tmp_path / "checkpoints" / "last.pt"


class TestRngState:
    def test_round_trip_through_weights_only(self, tmp_path):
        torch.manual_seed(1)
        np.random.seed(2)
        random.seed(3)
        atomic_torch_save({"rng": capture_rng_state()}, tmp_path / "r.pt")
        expected = (torch.rand(3), np.random.rand(3), random.random())
        restore_rng_state(torch.load(tmp_path / "r.pt", weights_only=True)["rng"])
        got = (torch.rand(3), np.random.rand(3), random.random())
        assert torch.equal(expected[0], got[0]) and np.array_equal(expected[1], got[1]) and expected[2] == got[2]


class TestStripModulePrefix:
    def test_strip(self):
        sd = {"module.a.weight": 1, "b": 2}
        assert strip_module_prefix(sd) == {"a.weight": 1, "b": 2}


class TestPreviousCheckpoint:
    """last.pt keeps its predecessor as last.prev.pt; a corrupt last.pt falls back to it with a warning."""

    def _ck(self, step):
        return {"kind": "fmd-train", "version": CHECKPOINT_VERSION, "model": {"w": torch.full((1,), float(step))},
                "step": step}

    def test_keeps_previous_and_falls_back(self, tmp_path, caplog):
        from fmnet.train.checkpoint import load_latest_checkpoint, save_training_checkpoint

        last = tmp_path / "checkpoints" / "last.pt"
        save_training_checkpoint(self._ck(1), last)
        assert not (last.parent / "last.prev.pt").exists(), "a first checkpoint has no predecessor"
        save_training_checkpoint(self._ck(2), last)
        assert load_checkpoint(last.parent / "last.prev.pt")["step"] == 1
        assert sorted(p.name for p in last.parent.iterdir()) == ["last.prev.pt", "last.pt"], "temporary file left"
        path, ck = load_latest_checkpoint(tmp_path)
        assert path == last and ck["step"] == 2
        last.write_bytes(last.read_bytes()[:100])  # truncated, e.g. by a full disk
        with caplog.at_level("WARNING"):
            path, ck = load_latest_checkpoint(tmp_path)
        assert path.name == "last.prev.pt" and ck["step"] == 1
        assert "last.pt" in caplog.text and "previous checkpoint" in caplog.text
        (last.parent / "last.prev.pt").write_bytes(b"")
        with pytest.raises(ValueError, match="no readable training checkpoint"):
            load_latest_checkpoint(tmp_path)

    def test_latest_falls_back_to_previous_when_last_is_missing(self, tmp_path):
        from fmnet.train.checkpoint import save_training_checkpoint

        save_training_checkpoint(self._ck(1), tmp_path / "checkpoints" / "last.prev.pt")
        assert latest_checkpoint(tmp_path) == tmp_path / "checkpoints" / "last.prev.pt"


class TestUnreadableFiles:
    @pytest.mark.parametrize("content, why", [(b"", "empty file"), (b"\x13\x37" * 500, "not a torch file"),
                                              (None, "not a readable FMD checkpoint")])
    def test_one_clear_message(self, tmp_path, content, why):
        import pickle

        path = tmp_path / "w.pt"
        if content is None:
            path.write_bytes(pickle.dumps(random.Random()))
        else:
            path.write_bytes(content)
        with pytest.raises(ValueError) as info:
            load_checkpoint(path)
        msg = str(info.value)
        assert why in msg and "w.pt" in msg and "weights_only=False" not in msg and "\n" not in msg, msg
