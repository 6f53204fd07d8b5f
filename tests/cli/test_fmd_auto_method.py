"""``fmd eval / compare --methods fmd-auto``: the default pipeline as an evaluation method."""

from __future__ import annotations

import json

from fmnet.cli import main
from fmnet.cli._evalcommon import METHODS, build_methods
from fmnet.pipeline.auto import AutoMethod


# checkpoint: the untrained small FMD of tests/conftest.py


def test_registered_and_built(checkpoint):
    assert "fmd-auto" in METHODS
    [m] = build_methods(["fmd-auto"], str(checkpoint), "cpu").values()
    assert isinstance(m, AutoMethod)


def test_compare_scores_fmd_auto_beside_fmd(checkpoint, tmp_path):
    out = tmp_path / "cmp"
    rc = main(["compare", "--format", "synthetic", "--option", "seed=3", "--size", "256x192", "--views", "2",
               "--limit", "1", "--methods", "fmd,fmd-auto", "--weights", str(checkpoint), "--bootstrap", "0",
               "--out", str(out), "--quiet"])
    assert rc == 0
    res = json.loads(next(out.glob("*.json")).read_text())
    auto = res["fmd-auto"]["2"]
    assert auto["failures"] == 0
    # seed 3 is textured enough for the classic pose: far better than an untrained network's
    assert auto["rot_deg"]["mean"] < 1.0 and auto["rot_deg"]["mean"] < res["fmd"]["2"]["rot_deg"]["mean"]
