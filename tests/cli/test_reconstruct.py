"""``fmd reconstruct``, ``fmd eval-trajectory`` and ``fmd view --export-glb`` end to end on three rendered frames
(the shipped network at 160x128)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from fmnet.cli import main
from fmnet.reconstruct import write_trajectory
from tests.fmnet.reconstruct._sequence import render_sequence


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli_rec")
    paths, K, c2w, _ = render_sequence(tmp / "frames", n=3, step=0.15)
    gt = write_trajectory(tmp / "gt.txt", list(range(3)), c2w, [p.name for p in paths])
    out = tmp / "out"
    rc = main(["reconstruct", str(tmp / "frames"), "--intrinsics", ",".join(str(K[i, j]) for i, j in
                                                                          ((0, 0), (1, 1), (0, 2), (1, 2))),
               "--out", str(out), "--size", "160x128", "--min-parallax", "0.02", "--device", "cpu",
               "--quiet"])
    return rc, out, gt, tmp


def test_reconstruct_writes_the_result(run, capsys):
    rc, out, _, _ = run
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_keyframes"] == 3 and summary["num_frames"] == 3
    for name in ("trajectory.txt", "fused.ply", "colmap/images.bin"):
        assert (out / name).is_file(), name


def test_eval_trajectory_prints_the_errors(run, capsys):
    _, out, gt, _ = run
    capsys.readouterr()
    assert main(["eval-trajectory", str(out / "trajectory.txt"), str(gt), "--json"]) == 0
    e = json.loads(capsys.readouterr().out)
    assert e["num_poses"] == 3 and e["ate_rmse"] < 0.02
    assert main(["eval-trajectory", str(out / "trajectory.txt"), str(gt)]) == 0
    assert "ATE RMSE (sim3)" in capsys.readouterr().out


def test_eval_trajectory_without_common_timestamps_fails_clearly(run, tmp_path, caplog):
    _, out, _, _ = run
    other = write_trajectory(tmp_path / "other.txt", [100, 101, 102], np.tile(np.eye(4), (3, 1, 1)), list("abc"))
    with caplog.at_level(logging.ERROR, logger="fmd"):
        assert main(["eval-trajectory", str(out / "trajectory.txt"), str(other)]) == 2
    assert "within max_dt" in caplog.text


def test_view_exports_a_glb(run, capsys):
    trimesh = pytest.importorskip("trimesh")
    _, out, _, tmp = run
    assert main(["view", str(out), "--export-glb", str(tmp / "scene.glb")]) == 0
    scene = trimesh.load(tmp / "scene.glb")
    assert {"cloud", "cameras", "trajectory"} <= set(scene.geometry)


def test_reconstruct_refuses_a_foreign_folder(run, tmp_path, caplog):
    _, _, _, tmp = run
    (tmp_path / "keep.txt").write_text("x")
    with caplog.at_level(logging.ERROR, logger="fmd"):
        rc = main(["reconstruct", str(tmp / "frames"), "--intrinsics", "100,100,80,60", "--out", str(tmp_path),
                   "--quiet"])
    assert rc == 2 and "not an fmd reconstruct result" in caplog.text
    assert (tmp_path / "keep.txt").exists()


def test_fusion_and_sweep_flags_reach_the_options():
    import argparse

    from fmnet.cli.reconstruct import add_parser, options_from_args

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    base = ["reconstruct", "frames", "--out", "o", "--intrinsics", "1,1,0,0"]
    default = options_from_args(parser.parse_args(base))
    assert default.fuse_depth == "sweep" and default.fusion.min_consistent == 2 and default.fusion.rel_tol == 0.02
    o = options_from_args(parser.parse_args(base + ["--fuse-depth", "network", "--fuse-views", "1", "--fuse-tol",
                                                    "0.05", "--sweep-neighbours", "3", "--sweep-planes", "48",
                                                    "--sweep-size", "400"]))
    assert o.fuse_depth == "network" and (o.fusion.min_consistent, o.fusion.rel_tol) == (1, 0.05)
    assert (o.sweep.neighbours, o.sweep.num_planes, o.sweep.max_side) == (3, 48, 400)
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--fuse-depth", "tsdf"])


def test_derotate_reaches_the_network(tmp_path, derotate_calls):
    """``--poses network --derotate 1``: every pair's network pass is ``FMD.predict(derotate=1)``; a bad value
    is refused by the options."""
    from fmnet.reconstruct import ReconstructOptions

    paths, K, _, _ = render_sequence(tmp_path / "frames", n=3, step=0.15)
    seen = derotate_calls
    intr = ",".join(str(K[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    rc = main(["reconstruct", str(tmp_path / "frames"), "--intrinsics", intr, "--out", str(tmp_path / "out"),
               "--size", "160x128", "--min-parallax", "0.02", "--device", "cpu", "--poses", "network",
               "--derotate", "1", "--max-frames", "2", "--no-refine", "--fuse-depth", "network", "--quiet"])
    # each pair: the outer predict(derotate=1) and its two passes (the first and the derotated one)
    assert rc == 0 and seen.count(1) >= 1 and seen == [1, 0, 0] * seen.count(1), seen
    with pytest.raises(ValueError, match="--derotate"):
        ReconstructOptions(intrinsics=intr, derotate=-1)
