"""CSV training logs: fixed header, truncation on resume, TensorBoard switch."""

from __future__ import annotations

import csv

from fmnet.train import TRAIN_COLUMNS, CsvLog, TrainLogger


class TestCsvLog:
    def test_write_and_truncate(self, tmp_path):
        log = CsvLog(tmp_path / "t.csv", ("step", "loss"))
        for s in range(1, 6):
            log.write({"step": s, "loss": 1.0 / s, "other": 3})
        log.truncate_after(3)
        log.write({"step": 4, "loss": None})
        with open(tmp_path / "t.csv") as fh:
            rows = list(csv.DictReader(fh))
        assert [r["step"] for r in rows] == ["1", "2", "3", "4"] and rows[-1]["loss"] == "", rows


class TestTrainLogger:
    def test_rows_and_disabled_rank(self, tmp_path):
        lg = TrainLogger(tmp_path / "a", tensorboard=False)
        lg.log_train({"step": 1, "stage": "flow", "loss": 2.0, "flow": 1.5})
        lg.log_val({"step": 1, "stage": "flow", "epe": 3.0})
        lg.close()
        with open(tmp_path / "a" / "train.csv") as fh:
            header = next(csv.reader(fh))
        assert tuple(header) == TRAIN_COLUMNS
        TrainLogger(tmp_path / "b", enabled=False).log_train({"step": 1})
        assert not (tmp_path / "b").exists(), "a non-zero rank wrote logs"
