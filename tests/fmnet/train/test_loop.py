"""Training loop: a few-step run and its outputs, kill-and-resume equality, DDP weight sync, bad-config errors."""

from __future__ import annotations

import copy
import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from fmnet.train import ConfigError, config_from_dict, load_checkpoint, train
from fmnet.train.checkpoint import latest_checkpoint
from tests.fmnet.train.standin import TINY, patch_build_dataset, to_toml

REPO = Path(__file__).resolve().parents[3]


def _cfg(**changes):
    d = copy.deepcopy(TINY)
    for key, value in changes.items():
        section, _, sub = key.partition("__")
        if sub:
            d.setdefault(section, {})[sub] = value
        else:
            d[section] = value
    return config_from_dict(d)


def _losses(path: Path) -> list[tuple[int, str, float]]:
    with open(path) as fh:
        return [(int(r["step"]), r["stage"], float(r["loss"])) for r in csv.DictReader(fh)]


def _flat(state: dict) -> torch.Tensor:
    return torch.cat([v.detach().float().reshape(-1) for _, v in sorted(state.items())])


class TestTrain:
    def test_smoke_outputs(self, tmp_path, monkeypatch, one_thread):
        patch_build_dataset(monkeypatch)
        cfg = _cfg(log={"every": 1, "image_every": 2, "checkpoint_every": 2, "tensorboard": True},
                   stages=[{"name": "flow", "steps": 2},
                           {"name": "fusion", "steps": 2, "max_views": 3, "mix_views": True}])
        before = {k: v.clone() for k, v in __import__("fmnet.train.loop", fromlist=["x"])
                  .model_from_config(cfg).state_dict().items()}
        res = train(cfg, tmp_path, quiet=True, command="fmd train (test)")
        assert res.step == 4, f"expected 4 steps, got {res.step}"
        for rel in ("checkpoints/last.pt", "checkpoints/best.pt", "train.csv", "val.csv", "resolved.json",
                    "images/step_0000002.png", "images/step_0000004.png"):
            assert (tmp_path / rel).is_file(), f"{rel} was not written"
        assert any((tmp_path / "tb").iterdir()), "no TensorBoard event file"
        rows = _losses(tmp_path / "train.csv")
        assert [r[0] for r in rows] == [1, 2, 3, 4] and [r[1] for r in rows] == ["flow"] * 2 + ["fusion"] * 2, rows
        assert all(torch.isfinite(torch.tensor(r[2])) for r in rows), f"non-finite loss in {rows}"
        ck = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
        assert ck["done"] and ck["step"] == 4 and ck["config"]["stages"][1]["name"] == "fusion"
        assert not any(k.startswith("module.") for k in ck["model"]), "checkpoint keys carry 'module.'"
        # the flow stage trains the flow-motion net only, fusion the depth net only
        after = ck["model"]
        changed = {k for k in after if not torch.equal(after[k], before[k])}
        assert any(k.startswith("flow_motion.") for k in changed), "flow-motion weights did not change"
        assert any(k.startswith("depth_net.") for k in changed), "depth weights did not change"
        with open(tmp_path / "val.csv") as fh:
            val = list(csv.DictReader(fh))
        assert [v["stage"] for v in val] == ["flow", "fusion"], val
        assert float(val[-1]["l1_rel"]) > 0 and float(val[0]["epe"]) > 0, val
        # the budget's clock beside every row: the CPU time so far, growing, as in the checkpoint
        cpu = [float(v["cpu_minutes"]) for v in val]
        assert 0 < cpu[0] < cpu[1] and abs(cpu[1] - ck["cpu_seconds"] / 60) < 1e-3, (cpu, ck["cpu_seconds"])
        with open(tmp_path / "train.csv") as fh:
            train_cpu = [float(r["cpu_minutes"]) for r in csv.DictReader(fh)]
        assert train_cpu == sorted(train_cpu) and train_cpu[0] > 0, train_cpu

    def test_keep_every_keeps_the_weights_of_those_steps(self, tmp_path, monkeypatch, one_thread):
        patch_build_dataset(monkeypatch)
        cfg = _cfg(log={"every": 1, "image_every": 0, "checkpoint_every": 3, "keep_every": 2,
                        "tensorboard": False}, stages=[{"name": "flow", "steps": 4}])
        train(cfg, tmp_path, quiet=True, command="fmd train (test)")
        kept = sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*.pt"))
        assert kept == ["step_0000002.pt", "step_0000004.pt"], kept
        from fmnet.checkpoint import read_checkpoint
        from fmnet.model import load_any_model
        last = load_checkpoint(tmp_path / "checkpoints" / "last.pt")["model"]
        final = load_any_model(tmp_path / "checkpoints" / "step_0000004.pt").state_dict()
        for k, v in last.items():  # float16 copies of the final weights
            torch.testing.assert_close(final[k], v.float(), rtol=2e-3, atol=1e-4)
        assert read_checkpoint(tmp_path / "checkpoints" / "step_0000002.pt")["extra"]["step"] == 2

    def test_existing_run_needs_resume(self, tmp_path, monkeypatch, one_thread):
        patch_build_dataset(monkeypatch)
        cfg = _cfg(stages=[{"name": "flow", "steps": 1}], val={"samples": 0})
        train(cfg, tmp_path, quiet=True)
        with pytest.raises(RuntimeError, match="--resume"):
            train(cfg, tmp_path, quiet=True)

    def test_batch_larger_than_data(self, tmp_path, monkeypatch):
        patch_build_dataset(monkeypatch)
        cfg = _cfg(optim={"batch_size": 9})
        with pytest.raises(ConfigError, match="batch size 9 is larger than the data"):
            train(cfg, tmp_path, quiet=True)
        assert not (tmp_path / "checkpoints").exists(), "a checkpoint was written before the check failed"

    def test_missing_data_path(self, tmp_path):
        cfg = _cfg(data={"format": "gta", "path": str(tmp_path / "nope"), "size": "64x64"})
        with pytest.raises(FileNotFoundError, match="data.path"):
            train(cfg, tmp_path / "run", quiet=True)


class TestResume:
    @pytest.mark.slow  # two training processes, one killed (about 8 s): make test-slow, run by CI
    def test_kill_and_resume_matches_uninterrupted(self, tmp_path, monkeypatch, one_thread):
        patch_build_dataset(monkeypatch)
        d = copy.deepcopy(TINY)
        d["val"]["samples"] = 0
        d["stages"] = [{"name": "flow", "steps": 4}, {"name": "depth", "steps": 2}]
        cfg = config_from_dict(d)
        ref = train(cfg, tmp_path / "ref", quiet=True)
        ref_losses = _losses(tmp_path / "ref" / "train.csv")

        cfg_path = tmp_path / "tiny.toml"
        cfg_path.write_text(to_toml(d))
        run_dir = tmp_path / "killed"
        cmd = [sys.executable, "-m", "tests.fmnet.train.standin", "train", "--config", str(cfg_path),
               "--out", str(run_dir), "--quiet"]
        env = dict(os.environ, OMP_NUM_THREADS="1")
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        deadline = time.time() + 60
        while latest_checkpoint(run_dir) is None and proc.poll() is None and time.time() < deadline:
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        output = proc.communicate()[0].decode()
        assert proc.returncode == -signal.SIGKILL, f"training ended before the kill (rc {proc.returncode}):\n{output}"
        killed_at = load_checkpoint(run_dir / "checkpoints" / "last.pt")["step"]
        assert 0 < killed_at < 6, f"checkpoint of the killed run is at step {killed_at}"

        res = train(cfg, run_dir, resume=True, quiet=True)
        assert res.step == 6, f"resumed run ended at step {res.step}"
        got = _losses(run_dir / "train.csv")
        assert [r[:2] for r in got] == [r[:2] for r in ref_losses], f"rows differ: {got} vs {ref_losses}"
        worst = max(abs(a[2] - b[2]) for a, b in zip(got, ref_losses))
        assert worst < 1e-5, f"loss trajectory differs by up to {worst:.3g} after resuming at step {killed_at}"
        diff = (_flat(res.model.state_dict()) - _flat(ref.model.state_dict())).abs().max().item()
        assert diff < 1e-5, f"final weights differ by up to {diff:.3g} from the uninterrupted run"


def _ddp_config():
    d = copy.deepcopy(TINY)
    d["val"]["samples"] = 0
    d["optim"]["batch_size"] = 1
    d["stages"] = [{"name": "flow", "steps": 1}, {"name": "depth", "steps": 1}]
    return config_from_dict(d)


def _ddp_worker(rank: int, world: int, port: int, out: str, result_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    patch_build_dataset()
    res = train(_ddp_config(), out, quiet=True, device="cpu")
    torch.save(_flat(res.model.state_dict()), Path(result_dir) / f"rank{rank}.pt")


class TestDistributed:
    def test_two_processes_stay_in_sync(self, tmp_path):
        import socket

        import torch.multiprocessing as mp

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        # fork: the workers inherit the imported modules instead of importing them again
        mp.start_processes(_ddp_worker, args=(2, port, str(tmp_path / "run"), str(tmp_path)), nprocs=2, join=True,
                           start_method="fork")
        w0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
        w1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
        diff = (w0 - w1).abs().max().item()
        assert diff == 0.0, f"weights of rank 0 and rank 1 differ by up to {diff:.3g}"
        from fmnet.train.loop import model_from_config

        torch.manual_seed(0)
        init = _flat(model_from_config(_ddp_config()).state_dict())
        assert (w0 - init).abs().max().item() > 0, "DDP training did not change the weights"
        ck = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
        assert ck["step"] == 2 and ck["position"] == 4, f"step {ck['step']}, data position {ck['position']}"
        assert not any(k.startswith("module.") for k in ck["model"]), "DDP checkpoint keys carry 'module.'"
        saved = _flat(ck["model"])
        assert torch.equal(saved, w0), "rank 0 checkpoint differs from the trained weights"


def test_validation_runs_in_fp32_whatever_predicts_default(monkeypatch):
    """The campaign's validation figures stay comparable across CPUs: fp32 during validation, the model's own
    default (``"auto"``) restored after it, also when the evaluation fails."""
    from fmnet import FMD
    from fmnet.train import loop
    from tests.fmnet._pair import tiny_config

    seen = []

    def fake_evaluate(methods, val_set, progress):
        seen.append(methods["fmd"].model.default_precision)
        raise RuntimeError("stop here")

    monkeypatch.setattr(loop, "evaluate", fake_evaluate)
    model = FMD(tiny_config())
    assert model.default_precision == "auto"
    with pytest.raises(RuntimeError, match="stop here"):
        loop._validate(model, [], torch.device("cpu"))
    assert seen == ["fp32"] and model.default_precision == "auto"
