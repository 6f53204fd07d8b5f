"""Training logs: CSV files (training curve and validation rows) and TensorBoard scalars.

``OUT/train.csv`` has one row per ``log.every`` steps, ``OUT/val.csv`` one row per validation; both keep a fixed
header so stages with different losses share one file (missing values are empty cells). On resume, rows of steps
after the checkpoint are dropped so the files read like those of an uninterrupted run. A new run (not a resume)
never appends to another run's rows: files left by an earlier run that saved no checkpoint are started afresh
(with a warning).
"""

from __future__ import annotations

import csv
import logging
import os
from pathlib import Path
from typing import Any

__all__ = ["TRAIN_COLUMNS", "VAL_COLUMNS", "CsvLog", "TrainLogger"]

# cpu_minutes: the training process's CPU time so far (the budget's clock, resumes included), so runs can be compared
# at equal CPU-minutes; files of runs older than the column have it empty
TRAIN_COLUMNS = ("step", "stage", "lr", "loss", "flow", "motion", "depth", "gradient", "epe", "rot_deg",
                 "trans_deg", "seconds_per_step", "photometric", "smoothness", "cpu_minutes")
log = logging.getLogger(__name__)

VAL_COLUMNS = ("step", "stage", "epe", "rot_deg", "trans_deg", "l1_inv", "sc_inv", "l1_rel", "samples",
               "failures", "cpu_minutes")


class CsvLog:
    """Append-only CSV with a fixed header; ``truncate_after(step)`` drops rows of later steps (resume).

    Args:
        path: the file.
        columns: the header.
        fresh: start a new file even if ``path`` exists (a new run); an existing file with rows is replaced,
            with a warning.
    """

    def __init__(self, path: str | Path, columns: tuple[str, ...], fresh: bool = False) -> None:
        self.path, self.columns = Path(path), columns
        if fresh and self.path.exists():
            with open(self.path, newline="") as fh:
                rows = sum(1 for _ in fh) - 1
            if rows > 0:
                log.warning("%s holds %d row(s) of an earlier run that left no checkpoint; starting it afresh for "
                            "this new run", self.path, rows)
        if fresh or not self.path.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_name(self.path.name + ".tmp")
            with open(tmp, "w", newline="") as fh:
                csv.writer(fh).writerow(columns)
            os.replace(tmp, self.path)

    def truncate_after(self, step: int) -> None:
        """Keeps only rows with ``step <= step`` (atomic rewrite)."""
        with open(self.path, newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if r.get("step") and int(r["step"]) <= step]
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=self.columns)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, self.path)

    def write(self, row: dict[str, Any]) -> None:
        """Appends one row (unknown keys ignored, floats written with 6 significant digits)."""
        def fmt(v: Any) -> Any:
            return f"{v:.6g}" if isinstance(v, float) else ("" if v is None else v)

        with open(self.path, "a", newline="") as fh:
            csv.writer(fh).writerow([fmt(row.get(c)) for c in self.columns])


class TrainLogger:
    """CSV + (optional) TensorBoard scalars under ``out_dir``; a no-op on ranks other than 0.

    Args:
        out_dir: the run folder.
        tensorboard: also write TensorBoard event files to ``out_dir/tb``.
        enabled: False on non-zero ranks.
        fresh: a new run: the CSV files start empty (never appended to an earlier run's rows); False when
            resuming (rows after the checkpoint are dropped by :meth:`truncate_after`).
    """

    def __init__(self, out_dir: str | Path, tensorboard: bool = True, enabled: bool = True,
                 fresh: bool = False) -> None:
        self.enabled = enabled
        self.out_dir = Path(out_dir)
        self.train_csv = self.val_csv = None
        self.tb = None
        if not enabled:
            return
        self.train_csv = CsvLog(self.out_dir / "train.csv", TRAIN_COLUMNS, fresh=fresh)
        self.val_csv = CsvLog(self.out_dir / "val.csv", VAL_COLUMNS, fresh=fresh)
        if tensorboard:
            from fmnet.extras import require_extra

            require_extra("train", "TensorBoard logging (log.tensorboard = true; false writes the CSV logs only)")
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(self.out_dir / "tb"))

    def truncate_after(self, step: int) -> None:
        """Drops CSV rows logged after ``step`` (called when resuming from a checkpoint at ``step``)."""
        if self.enabled:
            self.train_csv.truncate_after(step)
            self.val_csv.truncate_after(step)

    def _scalars(self, prefix: str, row: dict[str, Any], step: int) -> None:
        if self.tb is None:
            return
        for k, v in row.items():
            if k not in ("step", "stage") and isinstance(v, (int, float)) and v == v:
                self.tb.add_scalar(f"{prefix}/{k}", v, step)

    def log_train(self, row: dict[str, Any]) -> None:
        """One training row (keys of :data:`TRAIN_COLUMNS`)."""
        if self.enabled:
            self.train_csv.write(row)
            self._scalars("train", row, int(row["step"]))

    def log_val(self, row: dict[str, Any]) -> None:
        """One validation row (keys of :data:`VAL_COLUMNS`)."""
        if self.enabled:
            self.val_csv.write(row)
            self._scalars("val", row, int(row["step"]))

    def flush(self) -> None:
        if self.tb is not None:
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None
