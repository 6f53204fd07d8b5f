"""``fmd train``: a run from a TOML file, --set overrides, --check, clear errors, --resume and --export."""

from __future__ import annotations

import copy
import csv
import json

import pytest
import torch

from fmnet.cli import main
from tests.fmnet.train.standin import TINY, patch_build_dataset, to_toml


@pytest.fixture
def tiny_toml(tmp_path, monkeypatch):
    patch_build_dataset(monkeypatch)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    d = copy.deepcopy(TINY)
    d["stages"] = [{"name": "flow", "steps": 1}, {"name": "depth", "steps": 1}]
    path = tmp_path / "tiny.toml"
    path.write_text(to_toml(d))
    yield path
    torch.set_num_threads(n)


class TestTrainCommand:
    def test_run_resume_export(self, tiny_toml, tmp_path):
        out = tmp_path / "run"
        assert main(["train", "--config", str(tiny_toml), "--out", str(out), "--quiet",
                     "--set", "stages.depth.steps=2"]) == 0
        with open(out / "train.csv") as fh:
            rows = list(csv.DictReader(fh))
        assert [r["stage"] for r in rows] == ["flow", "depth", "depth"], "the --set override was not applied"
        saved = json.loads((out / "resolved.json").read_text())
        assert saved["stages"][1]["steps"] == 2, "resolved config does not hold the override"
        # resuming a finished run does nothing more
        assert main(["train", "--config", str(tiny_toml), "--out", str(out), "--quiet", "--resume",
                     "--set", "stages.depth.steps=2"]) == 0
        with open(out / "train.csv") as fh:
            assert len(list(csv.DictReader(fh))) == 3
        dest = tmp_path / "w" / "fmd_default.pt"
        assert main(["train", "--export", str(out), "--to", str(dest), "--quiet"]) == 0
        record = json.loads(dest.with_suffix(".json").read_text())
        assert record["sha256"] and record["finished"] and record["steps_done"] == 3
        assert record["command"].startswith("fmd") and record["config"]["stages"][1]["steps"] == 2
        assert (dest.parent / "fmd_default_train.csv").is_file() and (dest.parent / "fmd_default_val.csv").is_file()
        from fmnet.model import FMD

        sd = torch.load(dest, weights_only=True)["state_dict"]
        assert all(v.dtype == torch.float16 for v in sd.values() if v.is_floating_point()), "export is not fp16"
        FMD.load(dest)  # loads back (as float32)
        # the last weights instead of the best validation: the record says which
        last = tmp_path / "w" / "last.pt"
        assert main(["train", "--export", str(out), "--to", str(last), "--export-checkpoint", "last", "--quiet"]) == 0
        rec_last = json.loads(last.with_suffix(".json").read_text())
        assert rec_last["source_checkpoint"] == "last" and rec_last["exported_step"] == 3
        ck = torch.load(out / "checkpoints" / "last.pt", weights_only=True)["model"]
        got = torch.load(last, weights_only=True)["state_dict"]
        assert all(torch.equal(got[k], v.half()) for k, v in ck.items() if v.is_floating_point())
        from fmnet.train import export_run

        with pytest.raises(ValueError, match="'best' or 'last'"):
            export_run(out, tmp_path / "w" / "x.pt", checkpoint="final")
        # without --to the export stays in the run folder: the shipped weights are never replaced unless named
        from fmnet.model import DEFAULT_WEIGHTS

        before = DEFAULT_WEIGHTS.stat().st_mtime_ns
        assert main(["train", "--export", str(out), "--quiet"]) == 0
        assert (out / "export" / "fmd.pt").is_file() and (out / "export" / "fmd.json").is_file()
        assert DEFAULT_WEIGHTS.stat().st_mtime_ns == before

    def test_packaged_config_by_name(self, tmp_path, monkeypatch, capsys):
        monkeypatch.chdir(tmp_path)  # not the clone: only the installed package's configs can be found
        assert main(["train", "--config", "cpu_small", "--check", "--set", "data.options.length=8",
                     "--set", "val.samples=0"]) == 0
        resolved = json.loads(capsys.readouterr().out)
        assert resolved["data"]["format"] == "synthetic"
        assert main(["train", "--config", "cpu_small.toml", "--check", "--set", "val.samples=0"]) == 0

    def test_unknown_config_name_lists_packaged(self, tmp_path, monkeypatch, caplog):
        monkeypatch.chdir(tmp_path)
        assert main(["train", "--config", "cpu_smal", "--check"]) == 2
        assert "nor a packaged config" in caplog.text and "cpu_small" in caplog.text

    def test_packaged_configs_never_export_into_the_package(self):
        from fmnet.train.config import load_config, packaged_configs

        for name, path in packaged_configs().items():
            cfg = load_config(path)
            assert "fmnet/weights" not in cfg.export_to.replace("\\", "/"), f"{name}: export_to {cfg.export_to}"

    def test_check_prints_resolved_config(self, tiny_toml, capsys):
        assert main(["train", "--config", str(tiny_toml), "--check", "--set", "optim.lr=0.002"]) == 0
        assert json.loads(capsys.readouterr().out)["optim"]["lr"] == 0.002

    @pytest.mark.parametrize("args, message", [
        (["--set", "optim.lr=fast"], "optim.lr: expected float"),
        (["--set", "optim.nope=1"], "unknown key optim.nope"),
        (["--set", "optim.batch_size=50"], "larger than the data"),
        (["--set", "data.format=gta", "--set", "data.path=/no/such/dir"], "dataset not found"),
    ])
    def test_errors_before_training(self, tiny_toml, tmp_path, caplog, args, message):
        out = tmp_path / "bad"
        assert main(["train", "--config", str(tiny_toml), "--out", str(out), "--quiet", *args]) == 2
        assert message in caplog.text, caplog.text
        assert not (out / "checkpoints").exists(), "training started despite the bad config"

    def test_missing_config_file(self, tmp_path, caplog):
        assert main(["train", "--config", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")]) == 2
        assert "config: file not found" in caplog.text


class TestTrainRobustness:
    def test_resume_without_checkpoint_refused(self, tiny_toml, tmp_path, caplog):
        out = tmp_path / "run"
        assert main(["train", "--config", str(tiny_toml), "--out", str(out), "--quiet", "--resume"]) == 2
        assert "--resume" in caplog.text and "no training checkpoint" in caplog.text
        assert not (out / "train.csv").exists(), "a run started although --resume had nothing to resume"

    def test_corrupt_last_falls_back_and_new_run_does_not_append(self, tiny_toml, tmp_path, caplog):
        out = tmp_path / "run"
        args = ["train", "--config", str(tiny_toml), "--out", str(out), "--quiet"]
        assert main(args + ["--set", "log.checkpoint_every=1"]) == 0
        ck = out / "checkpoints"
        assert (ck / "last.prev.pt").is_file(), "the previous checkpoint was not kept"
        prev_step = torch.load(ck / "last.prev.pt", weights_only=True)["step"]
        (ck / "last.pt").write_bytes(b"\0" * 64)  # corrupted
        caplog.clear()
        with caplog.at_level("WARNING"):
            assert main(args + ["--resume", "--set", "log.checkpoint_every=1"]) == 0
        assert "previous checkpoint" in caplog.text, caplog.text
        with open(out / "train.csv") as fh:
            steps = [int(r["step"]) for r in csv.DictReader(fh)]
        assert steps == sorted(set(steps)) and steps[-1] == 2 and prev_step == 1, steps
        # both checkpoints unreadable: one line, exit 2
        for name in ("last.pt", "last.prev.pt"):
            (ck / name).write_bytes(b"")
        caplog.clear()
        assert main(args + ["--resume"]) == 2
        assert "no readable training checkpoint" in caplog.text and "Traceback" not in caplog.text
        # a new run in a folder with logs but no checkpoint starts its logs afresh
        for name in ("last.pt", "last.prev.pt"):
            (ck / name).unlink()
        # ... but only when told: best.pt alone is not overwritten without --overwrite (issue 23)
        best = (ck / "best.pt").read_bytes()
        caplog.clear()
        assert main(args) == 2
        assert "best.pt" in caplog.text and "--overwrite" in caplog.text, caplog.text
        assert (ck / "best.pt").read_bytes() == best
        assert main(args + ["--overwrite", "--resume"]) == 2
        assert main(args + ["--overwrite"]) == 0
        with open(out / "train.csv") as fh:
            steps = [int(r["step"]) for r in csv.DictReader(fh)]
        assert steps == [1, 2], f"the new run appended to the old run's rows: {steps}"
