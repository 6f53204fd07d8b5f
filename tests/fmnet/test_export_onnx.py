"""ONNX export (``fmnet.export_onnx``, ``fmd export``): onnxruntime reproduces ``predict`` at the same size.

The tests share one export of the shipped weights at a small size per session (``onnx_export``,
tests/fmnet/conftest.py, run first); ``fmd export`` exports a tiny network of its own. Both are in the ``slow``
group (``make test-slow``, which CI runs after ``make test``).
"""

from __future__ import annotations

import pytest
import torch

import fmnet
from fmnet.cli import main

ort = pytest.importorskip("onnxruntime", reason="onnxruntime is a test dependency (pip install -e .[test])")

from fmnet.export_onnx import (INPUT_NAMES, OUTPUT_NAMES, _inv3, check_export_inputs,  # noqa: E402
                               check_inputs_from_dataset, check_inputs_generated, check_onnx, compare_with_predict,
                               run_onnx, traceable_triangulation_scale)
from fmnet.model import MIN_PARALLAX_DEG, _triangulate_targets, triangulation_scale  # noqa: E402
from tests.fmnet._pair import render_pair, tiny_config  # noqa: E402
from tests.fmnet.conftest import ONNX_H as H  # noqa: E402
from tests.fmnet.conftest import ONNX_N as N  # noqa: E402
from tests.fmnet.conftest import ONNX_W as W  # noqa: E402


def _assert_agrees(err, depth=1e-2, pose=1e-3, flow=0.05):
    assert err["depth_log_ratio_median"] < depth, err
    assert err["depth_network_log_ratio_median"] < depth, err
    assert err["R_max_abs"] < pose and err["t_max_abs"] < pose, err
    assert err["flow_max_abs"] < flow, err


def test_graph_inputs_outputs(onnx_export_session):
    s = onnx_export_session
    ins = {i.name: tuple(i.shape) for i in s.get_inputs()}
    outs = {o.name: tuple(o.shape) for o in s.get_outputs()}
    assert [i.name for i in s.get_inputs()] == list(INPUT_NAMES)
    assert ins == {"source": (1, 3, H, W), "targets": (1, N, 3, H, W), "K": (1, 3, 3)}
    assert [o.name for o in s.get_outputs()] == list(OUTPUT_NAMES)
    assert outs == {"depth": (1, 1, H, W), "R": (1, N, 3, 3), "t": (1, N, 3), "flows": (1, N, 2, H, W),
                    "depth_network": (1, 1, H, W)}


def test_onnxruntime_matches_predict_on_a_rendered_pair(onnx_export, onnx_export_session):
    """Rendered views (not the random images of the trace), with the essential solve, its Sampson steps and the
    triangulation anchor in the graph: both depths, the poses and the flows agree with predict."""
    model, path = onnx_export
    p = render_pair(H, W, num_targets=N, seed=3)
    _assert_agrees(compare_with_predict(model, path, p.source, p.targets, p.K, session=onnx_export_session))


def test_graph_depth_is_predicts_default_scale(onnx_export, onnx_export_session):
    """``depth`` is predict's default (the triangulation scale), ``depth_network`` the network's own scale: the
    graph's factor between the two is predict's, and not 1 here (test_traceable_scale_equals_predicts checks the
    median itself)."""
    model, _ = onnx_export
    p = render_pair(H, W, num_targets=N, seed=3)
    out = run_onnx(onnx_export_session, p.source, p.targets, p.K)
    ref = model.predict(p.source, p.targets, p.K, precision="fp32")  # the graph is float32
    net = model.predict(p.source, p.targets, p.K, depth_scale="network", precision="fp32")
    factor = float((ref.depth / net.depth).median())
    graph_factor = float((out["depth"] / out["depth_network"]).median())
    assert abs(factor - 1) > 0.05 and abs(graph_factor / factor - 1) < 1e-3, (factor, graph_factor)
    assert float((out["depth"].log() - ref.depth.log()).abs().median()) < 1e-2


def test_checks_stay_outside_the_graph(onnx_export_session):
    """The graph runs whatever it is given; run_onnx applies predict's checks first (0..255 images included)."""
    s = onnx_export_session
    src, tgt = torch.rand(1, 3, H, W), torch.rand(1, N, 3, H, W)
    K = torch.tensor([[[60.0, 0.0, 34.5], [0.0, 60.0, 19.5], [0.0, 0.0, 1.0]]])
    bad_K = torch.tensor([[[0.0, 0.0, 40.0], [0.0, 50.0, 30.0], [0.0, 0.0, 1.0]]])
    with pytest.raises(ValueError, match="K"):
        run_onnx(s, src, tgt, bad_K)
    with pytest.raises(ValueError, match=r"source must hold values in \[0, 1\].*divide by 255"):
        run_onnx(s, src * 255, tgt, K)
    with pytest.raises(ValueError, match=r"targets must hold values in \[0, 1\]"):
        check_export_inputs(src, tgt * 255, K)
    with pytest.raises(ValueError, match="source"):
        check_export_inputs(src.clone().fill_(float("nan")), tgt, bad_K)
    out = run_onnx(s, torch.rand(1, 3, H, W), tgt, bad_K, check=False)  # no check in the graph
    assert out["depth"].shape == (1, 1, H, W)


def test_traceable_scale_equals_predicts():
    """The in-graph median (a sort) gives triangulation_scale's factor as predict computes it, including its
    fallback to 1 with too few pixels and an odd / even number of pixels."""
    torch.manual_seed(0)
    p = render_pair(24, 32, num_targets=2, seed=1)
    flows, K = p.flow, p.K.float()
    R, t = p.T_tgt_src[..., :3, :3].float(), p.T_tgt_src[..., :3, 3].float()
    for depth in (p.depth.float() * (0.5 + torch.rand_like(p.depth.float())), torch.full_like(p.depth.float(), 2.0)):
        tri = _triangulate_targets(flows, K, R, t, MIN_PARALLAX_DEG)
        ref = triangulation_scale(depth, flows, K, R, t, None, triangulated=tri)
        assert abs(float(ref[0]) - 1) > 1e-3
        torch.testing.assert_close(traceable_triangulation_scale(depth, flows, K, R, t), ref, rtol=0, atol=0)
    tiny = torch.zeros_like(depth)
    tiny[..., 10:13, 10:13] = 2.0  # 9 pixels with a depth: fewer than the 16 the median needs
    tri = _triangulate_targets(flows, K, R, t, MIN_PARALLAX_DEG)
    assert float(triangulation_scale(tiny, flows, K, R, t, None, triangulated=tri)[0]) == 1.0
    assert float(traceable_triangulation_scale(tiny, flows, K, R, t)[0]) == 1.0


def test_check_onnx_uses_other_inputs_and_catches_a_different_network(onnx_export, onnx_export_session):
    """check_onnx's default inputs are not the trace's (random images of seed 0); it passes the exported network
    and fails another one."""
    model, path = onnx_export
    inputs = check_inputs_generated(H, W, N)
    g = torch.Generator().manual_seed(0)
    trace_source = torch.rand(1, 3, H, W, generator=g)
    assert len(inputs) == 2 and all(not torch.equal(src, trace_source) for _, src, _, _ in inputs)
    report = check_onnx(model, path, inputs, session=onnx_export_session)
    assert [r["name"] for r in report] == [name for name, *_ in inputs] and all(r["ok"] for r in report), report
    torch.manual_seed(1)
    other = fmnet.FMD(model.config).eval()
    assert not any(r["ok"] for r in check_onnx(other, path, inputs[:1], session=onnx_export_session))


def test_check_inputs_from_real_pairs(onnx_export, onnx_export_session, real_data):
    """check_onnx on two real 7-Scenes pairs (``../shared/data/real``) resized to the graph's size."""
    model, path = onnx_export
    inputs = check_inputs_from_dataset("7scenes", real_data / "7scenes_redkitchen", H, W, N, limit=2, gap=2)
    assert len(inputs) == 2 and inputs[0][1].shape == (1, 3, H, W) and inputs[0][2].shape == (1, N, 3, H, W)
    for r in check_onnx(model, path, inputs, session=onnx_export_session):
        assert r["ok"], r
    with pytest.raises(ValueError, match="limit"):
        check_inputs_from_dataset("7scenes", real_data / "7scenes_redkitchen", H, W, N, limit=0)


def test_shipped_weights_export(onnx_export, onnx_export_session, real_data):
    """The shipped weights (the shared export, 2 targets): both depths, poses and flows agree with predict on a
    generated scene and on a real 7-Scenes group, and on the generated scene the default depth is not the network's
    own (the triangulation scale is not 1: the graph holds predict's default, not depth_scale="network")."""
    from fmnet.data import make_dataset

    model, path = onnx_export
    assert model.config == fmnet.load().config  # the shipped network's options, whatever they become
    s = make_dataset("synthetic", num_views=N + 1, size=(W, H), seed=3, length=1)[0]
    inputs = [("generated", s["source"][None], s["targets"][None], s["K"][None])]
    inputs += check_inputs_from_dataset("7scenes", real_data / "7scenes_redkitchen", H, W, N, limit=1, gap=2)
    report = check_onnx(model, path, inputs, session=onnx_export_session)
    for r in report:
        _assert_agrees(r, depth=1e-3)  # the shipped weights agree to about 1e-6 where the pose solve does
    assert abs(report[0]["depth_scale"] - 1) > 0.05, report[0]


def test_inv3_matches_linalg_inv():
    A = torch.randn(5, 3, 3, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(_inv3(A), torch.linalg.inv(A))


@pytest.mark.slow  # an export of its own (about 5 s): with the shared export's tests in make test-slow
def test_cli_export(tmp_path, capsys):
    """``fmd export --check`` (a tiny network with the paper's regressed pose: the quickest export) prints one line
    per check input, none of them the trace's, and with the real data also checks 7-Scenes pairs."""
    from tests.conftest import REAL_DATA

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    fmnet.FMD(tiny_config()).save(ckpt)
    out = tmp_path / "x" / "m.onnx"
    real = REAL_DATA / "7scenes_redkitchen"
    extra = ["--check-data", str(real), "--check-option", "gap=2", "--check-limit", "1"] if real.is_dir() else []
    assert main(["export", "--onnx", str(out), "--size", "64x32", "--views", "1", "--weights", str(ckpt),
                 "--check", "--quiet", *extra]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "median |log depth ratio|" in text
    assert "random images (seed 1)" in text and "generated scene (seed 1)" in text and "DIFFERS" not in text
    assert ("7scenes: " in text) == bool(extra)
    import onnx

    targets = onnx.load(str(out)).graph.input[1]  # the file's declared input (no second onnxruntime session)
    assert targets.name == "targets" and [d.dim_value for d in targets.type.tensor_type.shape.dim] == [1, 1, 3, 32, 64]
    assert main(["export", "--onnx", str(out), "--size", "64x32", "--views", "0", "--weights", str(ckpt)]) == 2


def test_cli_export_refuses_bad_check_options_before_exporting(tmp_path, caplog):
    out = tmp_path / "m.onnx"
    assert main(["export", "--onnx", str(out), "--size", "64x32", "--check-data", str(tmp_path / "nope")]) == 2
    assert "--check-data" in caplog.text and not out.exists()
    assert main(["export", "--onnx", str(out), "--size", "64x32", "--check", "--check-limit", "0"]) == 2
    assert "--check-limit" in caplog.text and not out.exists()
