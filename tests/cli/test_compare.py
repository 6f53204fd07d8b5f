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
