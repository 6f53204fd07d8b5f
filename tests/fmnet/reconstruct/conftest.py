"""Fixtures of the reconstruction tests: a tiny rendered sequence with its ground truth."""

from __future__ import annotations

import pytest

from tests.fmnet.reconstruct._sequence import render_sequence


@pytest.fixture(scope="package")
def sequence(tmp_path_factory):
    """Six 160x120 frames sliding sideways with their ground truth: ``(paths, K, cam2world, depths)``."""
    return render_sequence(tmp_path_factory.mktemp("seq"), n=6, step=0.15)
