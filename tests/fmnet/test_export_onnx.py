"""ONNX export (``fmnet.export_onnx``, ``fmd export``): onnxruntime reproduces ``predict`` at the same size."""

from __future__ import annotations

import pytest
import torch

import fmnet
from fmnet.cli import main

ort = pytest.importorskip("onnxruntime", reason="onnxruntime is a test dependency (pip install -e .[test])")

from fmnet.export_onnx import (INPUT_NAMES, OUTPUT_NAMES, _inv3, check_export_inputs,  # noqa: E402
                               compare_with_predict, export_onnx, onnx_session, run_onnx)

W, H, N = 96, 70, 2  # not multiples of 32: the replicate padding and the crop are inside the graph


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The shipped weights exported at 96x70 with 2 target views."""
    model = fmnet.load()
    path = export_onnx(model, tmp_path_factory.mktemp("onnx") / "fmd.onnx", width=W, height=H, views=N)
    return model, path


def test_graph_inputs_outputs(exported):
    _, path = exported
    s = onnx_session(path)
    ins = {i.name: tuple(i.shape) for i in s.get_inputs()}
    outs = {o.name: tuple(o.shape) for o in s.get_outputs()}
    assert [i.name for i in s.get_inputs()] == list(INPUT_NAMES)
    assert ins == {"source": (1, 3, H, W), "targets": (1, N, 3, H, W), "K": (1, 3, 3)}
    assert [o.name for o in s.get_outputs()] == list(OUTPUT_NAMES)
    assert outs == {"depth": (1, 1, H, W), "R": (1, N, 3, 3), "t": (1, N, 3), "flows": (1, N, 2, H, W)}


def test_onnxruntime_depth_matches_predict(exported):
    """Rendered views of a generated scene (not the random images of the trace): depth within 1% (median
    |log ratio|), the same poses and flows."""
    from fmnet.data import make_dataset

    model, path = exported
    s = make_dataset("synthetic", num_views=N + 1, size=(W, H), seed=3, length=1)[0]
    err = compare_with_predict(model, path, s["source"][None], s["targets"][None], s["K"][None])
    assert err["depth_log_ratio_median"] < 0.01
    assert err["R_max_abs"] < 1e-3 and err["t_max_abs"] < 1e-3
    assert err["flow_max_abs"] < 0.05


def test_checks_stay_outside_the_graph(exported):
    """The graph runs whatever it is given; run_onnx applies predict's checks first."""
    _, path = exported
    s = onnx_session(path)
    src, tgt = torch.rand(1, 3, H, W), torch.rand(1, N, 3, H, W)
    bad_K = torch.tensor([[[0.0, 0.0, 40.0], [0.0, 50.0, 30.0], [0.0, 0.0, 1.0]]])
    with pytest.raises(ValueError, match="K"):
        run_onnx(s, src, tgt, bad_K)
    with pytest.raises(ValueError, match="source"):
        check_export_inputs(src.fill_(float("nan")), tgt, bad_K)
    out = run_onnx(s, torch.rand(1, 3, H, W), tgt, bad_K, check=False)  # no check in the graph
    assert out["depth"].shape == (1, 1, H, W)


def test_inv3_matches_linalg_inv():
    A = torch.randn(5, 3, 3, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(_inv3(A), torch.linalg.inv(A))


def test_cli_export(tmp_path, capsys):
    torch.manual_seed(0)
    ckpt = tmp_path / "small.pt"
    fmnet.FMD(fmnet.FMDConfig.small()).save(ckpt)
    out = tmp_path / "x" / "m.onnx"
    assert main(["export", "--onnx", str(out), "--size", "64x32", "--views", "1", "--weights", str(ckpt),
                 "--check", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "median |log depth ratio|" in text
    assert tuple(onnx_session(out).get_inputs()[1].shape) == (1, 1, 3, 32, 64)
    assert main(["export", "--onnx", str(out), "--size", "64x32", "--views", "0", "--weights", str(ckpt)]) == 2
