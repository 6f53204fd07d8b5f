"""Fixtures of the reconstruction tests: a tiny rendered sequence and an untrained small network."""

from __future__ import annotations

import pytest
import torch

from tests.fmnet.reconstruct._sequence import render_sequence


@pytest.fixture(scope="package")
def sequence(tmp_path_factory):
    """Six 160x120 frames sliding sideways with their ground truth: ``(paths, K, cam2world, depths)``."""
    return render_sequence(tmp_path_factory.mktemp("seq"), n=6, step=0.15)


@pytest.fixture(scope="package")
def small_checkpoint(tmp_path_factory):
    """An untrained small FMD (the pair poses come from the classic pipeline in these tests)."""
    import fmnet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "small.pt"
    fmnet.FMD(fmnet.FMDConfig.small()).save(path, extra={"size": [160, 128]})
    return path
