"""``fmd compare``: the same samples through several methods, one side-by-side table and its files."""

from __future__ import annotations

import csv
import json

import torch

from fmnet.cli import main


def test_compare_writes_table_csv_json(tmp_path, capsys):
    from fmnet.config import FMDConfig
    from fmnet.model import FMD

    torch.manual_seed(0)
    weights = tmp_path / "fmd.pt"
    FMD(FMDConfig.small()).save(weights)
    out = tmp_path / "cmp"
    rc = main(["compare", "--format", "synthetic", "--option", "seed=2000", "--size", "96x64", "--limit", "1",
               "--methods", "fmd,classic", "--weights", str(weights), "--out", str(out), "--quiet"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| metric | fmd | classic |" in printed and "| samples | 1 | 1 |" in printed, printed
    assert (out / "compare.md").read_text() == printed
    res = json.loads((out / "compare.json").read_text())
    assert set(res) == {"fmd", "classic"} and all(set(v) == {"2"} for v in res.values())
    assert res["fmd"]["2"]["samples"] == res["classic"]["2"]["samples"] == 1
    with open(out / "compare.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows] == ["fmd", "classic"] and rows[0]["views"] == "2"
    common = 1 - res["classic"]["2"]["failures"]  # the classic pipeline may fail on this small image
    for row in ("| depth completeness (share of GT pixels) |", "| L1-rel, all GT pixels, holes filled |",
                f"| samples with common pixels | {common} | {common} |"):
        assert row in printed, row
    assert rows[0]["completeness_median"] == "1", "the network gives a depth at every pixel"
    assert res["fmd"]["2"]["intersection"]["methods"] == ["fmd", "classic"]
    assert res["fmd"]["2"]["rot_deg"]["median_ci"] is None, "one sample gives no interval"
    lines = [json.loads(x) for x in (out / "samples.jsonl").read_text().splitlines()]
    assert [r["method"] for r in lines] == ["fmd", "classic"] and "l1_rel" in lines[0]["values"]


def test_compare_bootstrap_options(tmp_path, capsys, monkeypatch):
    """--bootstrap / --bootstrap-seed reach the evaluation (a stand-in dataset and method keep it fast)."""
    import fmnet.cli._evalcommon as common
    from tests.fmnet.test_evaluate import oracle
    from tests.fmnet.train.standin import PlaneDataset

    ds = PlaneDataset(num_views=2, length=6)
    monkeypatch.setattr(common, "build_methods", lambda *a, **k: {"oracle": oracle(ds, 3.0)})
    monkeypatch.setattr("fmnet.data.make_dataset", lambda *a, **k: ds)
    seen = []
    for extra in ([], ["--bootstrap", "0"], ["--bootstrap", "200", "--bootstrap-seed", "5"]):
        out = tmp_path / f"cmp{len(seen)}"
        assert main(["compare", "--format", "synthetic", "--methods", "fmd", "--out", str(out), "--quiet",
                     *extra]) == 0
        seen.append(json.loads((out / "compare.json").read_text())["oracle"]["2"])
    capsys.readouterr()
    assert seen[0]["bootstrap"]["resamples"] == 1000 and seen[0]["l1_inv"]["median_ci"] is not None
    assert seen[1]["l1_inv"]["median_ci"] is None and seen[1]["bootstrap"]["resamples"] == 0
    assert seen[2]["bootstrap"] == {"resamples": 200, "seed": 5, "confidence": 0.95, "unit": "sample",
                              "min_samples": 5}
