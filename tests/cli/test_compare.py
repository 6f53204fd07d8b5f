"""``fmd compare``: the same samples through several methods, one side-by-side table and its files."""

from __future__ import annotations

import csv
import json

import pytest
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


def _doc_block(first_line: str) -> str:
    """The fenced code block of docs/api.md that starts with ``first_line``."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "api.md").read_text()
    start = text.index("```python\n" + first_line + "\n") + len("```python\n")
    return text[start:text.index("\n```", start) + 1]


def test_documented_user_method_runs(tmp_path, monkeypatch, capsys):
    """docs/api.md's own-method example as written: the module, the Python use, then --methods module:callable."""
    import runpy

    import fmnet.cli._evalcommon as common
    from tests.fmnet.train.standin import PlaneDataset

    module = _doc_block("# my_methods.py: methods of your own for fmd eval / fmd compare")
    (tmp_path / "my_methods.py").write_text(module)
    (tmp_path / "use.py").write_text(_doc_block("# score them from Python"))
    monkeypatch.syspath_prepend(str(tmp_path))  # what PYTHONPATH=. does for the documented command
    monkeypatch.delitem(__import__("sys").modules, "my_methods", raising=False)
    env = runpy.run_path(str(tmp_path / "use.py"))
    e = env["results"]["farneback"]["3"]
    assert e["failures"] == 0 and e["l1_rel"]["median"] is not None and e["rot_deg"]["median"] is None, e
    assert env["results"]["sideways"]["3"]["failures"] == 0, env["results"]["sideways"]["3"]["failure_reasons"]

    ds = PlaneDataset(num_views=2, length=3)
    monkeypatch.setattr("fmnet.data.make_dataset", lambda *a, **k: ds)
    out = tmp_path / "cmp"
    methods = "my_methods:FarnebackTriangulation,my_methods:sideways,trivial"
    assert common.parse_methods(methods) == methods.split(",")
    assert main(["compare", "--format", "synthetic", "--methods", methods, "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "compare.json").read_text())
    assert list(res) == methods.split(",")
    side, triv = res["my_methods:sideways"]["2"], res["trivial"]["2"]
    assert side["failures"] == 0 and side["l1_rel"]["median"] == pytest.approx(triv["l1_rel"]["median"])
    far = res["my_methods:FarnebackTriangulation"]["2"]
    assert far["rot_deg"]["median"] is None and sum(far["failure_reasons"].values()) == far["failures"]
    assert "| failure reasons (samples) |" in capsys.readouterr().out


def test_methods_from_entry_points_and_errors(tmp_path, monkeypatch):
    import importlib.metadata as md

    import fmnet.cli._evalcommon as common
    from fmnet.evaluate import TrivialMethod

    ep = md.EntryPoint(name="my-trivial", value="fmnet.evaluate:TrivialMethod", group="fmd.methods")
    monkeypatch.setattr(md, "entry_points", lambda group=None, **kw: [ep] if group in (None, "fmd.methods") else [])
    assert common.parse_methods("trivial,my-trivial") == ["trivial", "my-trivial"]
    built = common.build_methods(["trivial", "my-trivial"], None, "cpu")
    assert all(isinstance(m, TrivialMethod) for m in built.values())
    assert "trivial" in common.METHODS and common.METHODS == tuple(common.METHOD_FACTORIES)
    with pytest.raises(ValueError, match=r"unknown method 'nope'.*entry points: my-trivial; or module:callable"):
        common.parse_methods("fmd,nope")
    with pytest.raises(ValueError, match="'trivial' given more than once"):
        common.parse_methods("trivial,trivial")
    with pytest.raises(ValueError, match=r"cannot import module 'no_such_pkg_xyz.mod' \(No module named"):
        common.build_methods(["no_such_pkg_xyz.mod:method"], None, "cpu")
    with pytest.raises(ValueError, match=r"cannot be called as method\(source, targets, K\)"):
        common.build_methods(["os:getcwd"], None, "cpu")
    rc = main(["compare", "--format", "synthetic", "--methods", "no_such_pkg_xyz:m", "--out", str(tmp_path / "c"),
               "--quiet"])
    assert rc != 0 and not (tmp_path / "c" / "compare.json").exists()
