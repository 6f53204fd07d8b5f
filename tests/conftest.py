"""Shared test configuration: one torch thread per xdist worker, shared paths and tolerances."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = Path(os.environ.get("FMD_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    """Root of ../shared/data/real; skips the test with a clear reason when it is absent."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real sample data not found at {REAL_DATA} (set FMD_REAL_DATA to point at it)")
    return REAL_DATA


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained small FMD saved as a checkpoint trained at 64x48 (the small preset's size), for the inference
    tests (``fmd infer``, the pipeline); modules may define their own ``checkpoint`` instead."""
    import fmnet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "small.pt"
    fmnet.FMD(fmnet.FMDConfig.small()).save(path, extra={"size": [64, 48]})
    return path
