"""End-to-end tests of ``fmd demo`` (in-process) with a tmp checkpoint of an untrained small FMD at a small size.

The classic baseline is replaced by a stand-in returning the ground truth (the real one has its own tests and
takes tens of seconds), which also checks the demo's error computation: ground truth must score zero.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
import torch

import baselines.classic
import fmnet
from fmnet.cli import main
from fmnet.cli.demo import errors_against_truth
from fmnet.io import read_ply, read_poses_txt


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "small.pt"
    fmnet.FMD(fmnet.FMDConfig.small()).save(path)
    return path


class _GroundTruthMethod:
    """Stands in for ClassicMethod: returns the poses and depth of the demo's own scene."""

    truth = None

    def __call__(self, source, targets, K):
        n = targets.shape[0]
        s = _GroundTruthMethod.truth
        return {"R": s["T_tgt_src"][:n, :3, :3], "t": s["T_tgt_src"][:n, :3, 3], "depth": s["depth"][0],
                "failed": False, "info": {"targets": [{"failed": False}] * n}}


class TestDemo:
    def test_end_to_end_with_stand_in_baseline(self, checkpoint, tmp_path, monkeypatch, capsys):
        from fmnet.data import make_dataset

        _GroundTruthMethod.truth = make_dataset("synthetic", num_views=4, size=(64, 32), seed=5, length=1)[0]
        monkeypatch.setattr(baselines.classic, "ClassicMethod", _GroundTruthMethod)
        rc = main(["demo", "--weights", str(checkpoint), "--out", str(tmp_path), "--size", "64x32", "--seed", "5",
                   "--device", "cpu", "--quiet"])
        assert rc == 0
        printed = capsys.readouterr().out
        lines = [line.split() for line in printed.splitlines()]
        rows = {(r[0], r[1]): r for r in lines if len(r) >= 9 and r[0] in ("2", "4")}
        assert set(rows) == {(v, m) for v in ("2", "4")
                             for m in ("fmd", "fmd-auto", "classic", "fmd+classic-pose")}, printed
        for views in ("2", "4"):  # the default pipeline's row names its pose sources
            assert "poses:" in " ".join(rows[(views, "fmd-auto")]), printed
        for views in ("2", "4"):  # given the (here exact) classic poses, the network's pose errors are zero
            posed = [float(x) for x in rows[(views, "fmd+classic-pose")][2:4]]
            assert max(posed) < 1e-3, f"{views} views: pose errors {posed} with the true poses given"
        for views in ("2", "4"):
            fmd_row = rows[(views, "fmd")]
            assert all(np.isfinite(float(x)) for x in fmd_row[2:9]), f"non-finite fmd errors: {fmd_row}"
            gt_row = [float(x) for x in rows[(views, "classic")][2:7]]
            assert max(gt_row) < 1e-3, f"ground truth scored {gt_row} instead of 0 (error computation wrong)"
            assert rows[(views, "classic")][7] == "-", "the stand-in has no flow, yet an EPE was printed"
        for views, n in ((2, 1), (4, 3)):
            folder = tmp_path / f"views{views}"
            depth = np.load(folder / "depth.npy")
            assert depth.shape == (32, 64) and np.isfinite(depth).all()
            names, T = read_poses_txt(folder / "poses.txt")
            assert len(names) == n and T.shape == (n, 4, 4)
            assert read_ply(folder / "points.ply")[0].shape[0] == int((depth > 0).sum())
            summary = cv2.imread(str(folder / "summary.png"))
            assert summary is not None and summary.shape[1] == 64 * (n + 3), "summary lacks the ground-truth panel"
            assert cv2.imread(str(folder / "classic_depth_color.png")) is not None

    def test_missing_shipped_weights_message(self, monkeypatch, tmp_path, caplog):
        missing = tmp_path / "fmd_default.pt"
        # fmnet's own name first: it resolves lazily from fmnet.model, so patched after fmnet.model it would record
        # (and restore) the patched value, leaking the missing path into later tests of the same process
        monkeypatch.setattr(fmnet, "DEFAULT_WEIGHTS", missing)
        monkeypatch.setattr(fmnet.model, "DEFAULT_WEIGHTS", missing)
        monkeypatch.setattr(fmnet.cli.demo, "DEFAULT_WEIGHTS", missing)
        with caplog.at_level(logging.ERROR):
            rc = main(["demo", "--out", str(tmp_path / "o"), "--no-classic", "--quiet"])
        assert rc == 2
        assert str(missing) in caplog.text and "fmd train" in caplog.text

    def test_help_has_examples(self, capsys):
        with pytest.raises(SystemExit):
            main(["demo", "--help"])
        assert "examples:" in capsys.readouterr().out


class TestErrorsAgainstTruth:
    def test_zero_for_truth_and_failed_left_out(self):
        R = torch.eye(3).repeat(2, 1, 1)
        t = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]])
        d = torch.rand(1, 8, 8) + 1
        f = torch.randn(2, 2, 8, 8)
        e = errors_against_truth(R, t * 3, d * 2, R, t, d, flows=f, flows_gt=f, flows_valid=torch.ones(2, 1, 8, 8))
        assert max(e.values()) < 1e-6, f"scaled ground truth scored {e}"
        shifted = errors_against_truth(R, t, d, R, t, d, flows=f + torch.tensor([3.0, 4.0])[:, None, None],
                                       flows_gt=f)
        assert abs(shifted["epe"] - 5.0) < 1e-5, f"EPE of a (3, 4) px shift is {shifted['epe']}, not 5"
        bad = errors_against_truth(R, torch.tensor([[0.0, 0, 1], [0, 1.0, 0]]), d, R, t, d,
                                   valid=torch.tensor([False, True]))
        assert bad["trans_deg"] < 1e-6, "a failed target was not left out"
        none = errors_against_truth(R, t, torch.zeros(1, 8, 8), R, t, d, valid=torch.tensor([False, False]))
        assert all(np.isnan(v) for v in none.values())
