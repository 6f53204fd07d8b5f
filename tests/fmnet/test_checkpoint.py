"""Tests of fmnet.checkpoint: round trip, fp16 storage, atomic write, DDP prefixes, config and key checks, the
device check and the shipped weights' recorded sha256."""

from __future__ import annotations

import json
import logging
import shutil

import pytest
import torch

import fmnet
import fmnet.model
from fmnet.checkpoint import (FORMAT, VERSION, check_device, check_recorded_sha256, config_differences, load_into,
                              read_checkpoint, save_checkpoint)
from fmnet.model import FMD
from tests.fmnet._pair import make_K, tiny_config

_S, _T, _K = torch.rand(1, 3, 64, 64), torch.rand(1, 1, 3, 64, 64), make_K(1, 64, 64)


@pytest.fixture
def model():
    torch.manual_seed(0)
    return FMD(tiny_config()).eval()


class TestSaveCheckpoint:
    def test_round_trip(self, model, tmp_path):
        path = model.save(tmp_path / "sub" / "m.pt", extra={"step": 7, "metrics": {"epe": 1.5}, "cmd": "fmd x"})
        assert path.is_file() and [p.name for p in path.parent.iterdir()] == ["m.pt"], "temporary file left"
        back = FMD.load(path).eval()
        assert back.config == model.config
        a, b = model.predict(_S, _T, _K), back.predict(_S, _T, _K)
        assert torch.equal(a.depth, b.depth) and torch.equal(a.R, b.R)
        ckpt = read_checkpoint(path)
        assert ckpt["format"] == FORMAT and ckpt["version"] == VERSION
        assert ckpt["extra"] == {"step": 7, "metrics": {"epe": 1.5}, "cmd": "fmd x"}
        json.dumps(ckpt["config"])

    def test_weights_only_loadable(self, model, tmp_path):
        path = model.save(tmp_path / "m.pt")
        raw = torch.load(path, weights_only=True)
        assert set(raw) == {"format", "version", "config", "state_dict", "dtype", "extra"}

    def test_half(self, model, tmp_path):
        full, half = model.save(tmp_path / "f.pt"), model.save(tmp_path / "h.pt", half=True)
        assert half.stat().st_size < 0.75 * full.stat().st_size
        assert all(v.dtype == torch.float16 for v in torch.load(half, weights_only=True)["state_dict"].values())
        back = FMD.load(half)
        assert all(q.dtype == torch.float32 for q in back.parameters())
        for (n, a), b in zip(model.state_dict().items(), back.state_dict().values()):
            err = (a - b).abs().max().item()
            assert err <= 1e-3 * max(1.0, a.abs().max().item()), f"{n} differs by {err} after fp16 storage"

    def test_strips_ddp_prefix(self, model, tmp_path):
        wrapped = torch.nn.DataParallel(model)
        path = save_checkpoint(wrapped, tmp_path / "m.pt")
        keys = list(torch.load(path, weights_only=True)["state_dict"])
        assert not any(k.startswith("module.") for k in keys)
        load_into(wrapped, path)
        FMD.load(path)

    def test_bad_extra(self, model, tmp_path):
        with pytest.raises(ValueError, match="extra"):
            model.save(tmp_path / "m.pt", extra=[1, 2])  # type: ignore[arg-type]


class TestLoad:
    def test_older_config_without_new_field_loads(self, model, tmp_path):
        """A checkpoint written before a config field existed loads when the field's default matches."""
        path = model.save(tmp_path / "m.pt")
        raw = torch.load(path, weights_only=True)
        assert raw["config"]["flow"].pop("normalize_features") is False
        torch.save(raw, tmp_path / "old.pt")
        back = FMD.load(tmp_path / "old.pt")
        assert back.config == model.config
        raw["config"]["flow"]["no_such_field"] = 1
        torch.save(raw, tmp_path / "newer.pt")
        with pytest.raises(ValueError, match="no_such_field"):
            load_into(model, tmp_path / "newer.pt")

    def test_other_config_names_difference(self, model, tmp_path):
        path = model.save(tmp_path / "m.pt")
        other = FMD(tiny_config(joint=False))
        with pytest.raises(ValueError, match="joint: True != False"):
            load_into(other, path)

    def test_missing_and_unexpected_keys(self, model, tmp_path):
        path = model.save(tmp_path / "m.pt")
        raw = torch.load(path, weights_only=True)
        name = next(iter(raw["state_dict"]))
        raw["state_dict"]["extra.weight"] = raw["state_dict"].pop(name)
        torch.save(raw, tmp_path / "bad.pt")
        with pytest.raises(ValueError, match=r"missing \['" + name.replace(".", r"\.")):
            FMD.load(tmp_path / "bad.pt")
        with pytest.raises(ValueError, match="unexpected"):
            load_into(model, tmp_path / "bad.pt")

    def test_wrong_shape(self, model, tmp_path):
        raw = torch.load(model.save(tmp_path / "m.pt"), weights_only=True)
        name = next(iter(raw["state_dict"]))
        raw["state_dict"][name] = torch.zeros(1)
        torch.save(raw, tmp_path / "bad.pt")
        with pytest.raises(ValueError, match="shapes"):
            load_into(model, tmp_path / "bad.pt")

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nope.pt"):
            FMD.load(tmp_path / "nope.pt")

    @pytest.mark.parametrize("payload,match", [({"a": 1}, "not an FMD checkpoint"),
                                               ({"format": FORMAT, "version": 99}, "version 99"),
                                               ({"format": FORMAT, "version": VERSION, "config": {}},
                                                "state_dict")])
    def test_not_a_checkpoint(self, tmp_path, payload, match):
        torch.save(payload, tmp_path / "x.pt")
        with pytest.raises(ValueError, match=match):
            read_checkpoint(tmp_path / "x.pt")

    def test_refuses_pickled_objects(self, tmp_path):
        torch.save({"format": FORMAT, "obj": object()}, tmp_path / "x.pt")
        with pytest.raises(ValueError, match="not a readable FMD checkpoint"):
            read_checkpoint(tmp_path / "x.pt")

    def test_corrupt_file(self, tmp_path):
        (tmp_path / "x.pt").write_bytes(b"garbage")
        with pytest.raises(ValueError, match="readable"):
            read_checkpoint(tmp_path / "x.pt")

    def test_bad_config_in_checkpoint(self, model, tmp_path):
        raw = torch.load(model.save(tmp_path / "m.pt"), weights_only=True)
        raw["config"]["bogus"] = 1
        torch.save(raw, tmp_path / "bad.pt")
        with pytest.raises(ValueError, match="bogus"):
            FMD.load(tmp_path / "bad.pt")


class TestDevice:
    """A device the machine lacks is named as such, not reported as a broken checkpoint (torch's own error for
    map_location="cuda" without CUDA is a RuntimeError about deserialising)."""

    @pytest.fixture
    def no_cuda(self, monkeypatch):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)

    @pytest.mark.parametrize("device", ["cuda", "cuda:0", torch.device("cuda")])
    def test_load_without_cuda(self, no_cuda, device):
        with pytest.raises(ValueError, match="CUDA is not available") as err:
            fmnet.load(device=device)
        assert "checkpoint" not in str(err.value) and "use device='cpu'" in str(err.value)

    def test_fmd_load_and_read_checkpoint_without_cuda(self, no_cuda, model, tmp_path):
        path = model.save(tmp_path / "m.pt")
        for call in (lambda: FMD.load(path, map_location="cuda"), lambda: read_checkpoint(path, map_location="cuda")):
            with pytest.raises(ValueError, match="device 'cuda': CUDA is not available"):
                call()

    def test_index_past_the_devices(self, monkeypatch):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
        with pytest.raises(ValueError, match=r"'cuda:3': this machine has 1 CUDA device\(s\), cuda:0 to cuda:0"):
            check_device("cuda:3")
        assert check_device("cuda:0") == torch.device("cuda:0")

    @pytest.mark.parametrize("device", ["gpu", "cuda:x", ""])
    def test_not_a_device(self, device):
        with pytest.raises(ValueError, match="is not a torch device"):
            fmnet.load(device=device)

    def test_cpu(self):
        assert check_device("cpu") == torch.device("cpu")


class TestShippedSha256:
    def test_shipped_file_matches_its_record(self):
        assert check_recorded_sha256(fmnet.DEFAULT_WEIGHTS) is True

    @pytest.fixture
    def shipped_copy(self, tmp_path, monkeypatch):
        """A copy of the shipped weights and record, loaded by ``fmnet.load()`` as the shipped file."""
        dest = tmp_path / "weights" / "fmd_default.pt"
        dest.parent.mkdir()
        shutil.copyfile(fmnet.DEFAULT_WEIGHTS, dest)
        shutil.copyfile(fmnet.DEFAULT_WEIGHTS.with_suffix(".json"), dest.with_suffix(".json"))
        monkeypatch.setattr(fmnet.model, "DEFAULT_WEIGHTS", dest)
        return dest

    def test_modified_weights_are_refused(self, shipped_copy):
        raw = torch.load(shipped_copy, weights_only=True)
        name = next(iter(raw["state_dict"]))
        raw["state_dict"][name] = raw["state_dict"][name] + 1  # still a readable, loadable checkpoint
        torch.save(raw, shipped_copy)
        with pytest.raises(ValueError, match=r"weights '.*fmd_default\.pt' do not match their record .*sha256"):
            fmnet.load()
        FMD.load(shipped_copy)  # the file itself reads: the refusal is the hash check

    def test_record_without_sha256_warns_and_loads(self, shipped_copy, caplog):
        record = json.loads(shipped_copy.with_suffix(".json").read_text())
        del record["sha256"]
        shipped_copy.with_suffix(".json").write_text(json.dumps(record))
        with caplog.at_level(logging.WARNING, logger="fmnet.model"):
            fmnet.load()
        assert "no sha256 record" in caplog.text

    def test_other_paths_are_not_checked(self, model, tmp_path):
        path = model.save(tmp_path / "m.pt")
        (tmp_path / "m.json").write_text(json.dumps({"sha256": "0" * 64}))
        assert isinstance(fmnet.load(path), FMD)  # only the shipped file is held to its record
        with pytest.raises(ValueError, match="do not match"):
            check_recorded_sha256(path)


class TestConfigDifferences:
    def test_nested(self):
        d = config_differences({"a": 1, "b": {"c": [1, 2]}}, {"a": 1, "b": {"c": [1, 3]}, "e": 0})
        assert d == ["b.c: [1, 2] != [1, 3]", "e: <missing> != 0"]
