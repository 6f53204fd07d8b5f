"""The whole reconstruction on a tiny rendered sequence, with the shipped network at 160x128 (an untrained one gives
flow that the pipeline rightly marks invalid everywhere)."""

import json

import numpy as np
import pycolmap
import pytest

from fmnet.io import read_ply
from fmnet.reconstruct import (KeyframeConfig, ReconstructOptions, evaluate_trajectory, read_trajectory,
                               reconstruct)
from fmnet.reconstruct import run as run_module


def _options(K, **kw):
    return ReconstructOptions(intrinsics=K, size=(160, 128), keyframes=KeyframeConfig(min_parallax=0.02),
                              device="cpu", **kw)


@pytest.fixture(scope="module")
def result(sequence, tmp_path_factory):
    paths, K, _, _ = sequence
    out = tmp_path_factory.mktemp("rec") / "out"
    frames = [paths[0], paths[0], *paths[1:3]]  # a repeated frame: skipped for its parallax
    return reconstruct(frames, out=out, options=_options(K)), out


def test_every_frame_is_a_keyframe_or_skipped_with_a_reason(result):
    r, out = result
    assert [f["status"] for f in r.frames] == ["keyframe", "skipped", "keyframe", "keyframe"]
    assert "parallax" in r.frames[1]["reason"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_frames"] == 4 and summary["num_keyframes"] == 3 and not summary["interrupted"]
    assert [f["name"] for f in summary["frames"]] == [f["name"] for f in r.frames]


def test_trajectory_matches_the_ground_truth(result, sequence):
    r, out = result
    _, _, c2w, _ = sequence
    stamps, T = read_trajectory(out / "trajectory.txt")
    assert stamps.tolist() == [0, 1, 2]
    np.testing.assert_allclose(T, r.cam2world, atol=1e-6)
    e = evaluate_trajectory(out / "trajectory.txt", (np.arange(6.0), c2w))
    assert e.num_poses == 3
    assert e.ate_rmse < 0.05 * e.gt_path_length  # the path is 0.3 m: a few millimetres of error
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-9)  # world = the first keyframe's camera
    assert np.linalg.norm(T[1, :3, 3]) == pytest.approx(1.0, rel=1e-6)  # unit = the first pair's distance


def test_colmap_model_reads_back_with_its_reprojection_error(result):
    r, out = result
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    assert rec.num_reg_images() == 3 and rec.num_points3D() > 30
    assert rec.compute_mean_reprojection_error() == pytest.approx(r.mean_reprojection_error, rel=1e-6)
    assert r.mean_reprojection_error < 1.0
    # its cameras are the trajectory's
    img = rec.find_image_with_name("frame_002.png")
    M = np.eye(4)
    M[:3, :4] = img.cam_from_world().matrix()
    np.testing.assert_allclose(np.linalg.inv(M), r.cam2world[2], atol=1e-6)


def test_keyframe_depth_and_fused_cloud(result, sequence):
    r, out = result
    _, _, c2w, depths = sequence
    for k in r.summary["keyframes"]:
        d = np.load(out / k["folder"] / "depth.npy")
        assert d.shape[-2:] == (120, 160) and (d > 0).any()
    pts, cols = read_ply(out / "fused.ply")
    assert len(pts) == len(r.points) > 100 and cols.shape == pts.shape
    # the world is the first keyframe's camera: scaled to the true units, the cloud lies on the true surfaces
    # (the camera centres are collinear here, so a Sim(3) fit of them would leave the roll about the line free)
    c = r.cam2world[:, :3, 3]
    s = np.linalg.norm(c2w[2, :3, 3] - c2w[0, :3, 3]) / np.linalg.norm(c[2] - c[0])
    X = pts.astype(np.float64) * s
    ratio = np.full(len(X), np.nan)
    for j in (2, 1, 0):  # the keyframes' true cameras (identity rotations): each point against one that sees it
        Xj = X - (c2w[j, :3, 3] - c2w[0, :3, 3])
        uv = Xj @ sequence[1].T
        u, v = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
        inside = (Xj[:, 2] > 0) & (u >= 0) & (u < 160) & (v >= 0) & (v < 120)
        ratio[inside] = Xj[inside, 2] / depths[j][v[inside], u[inside]]
    assert r.summary["fusion"]["depth"] == ["sweep"] * 3
    assert np.isfinite(ratio).mean() > 0.9
    # the plane sweep's depth with the adjusted poses has the true shape: after one scale (these three keyframes'
    # poses are some percent off in scale between each other) the depth is within 3% (2.3% measured); the pair depth
    # of the pipeline, which fuse_depth="network" fuses, is 5.4% off here after its best scale
    assert np.nanmedian(np.abs(ratio / np.nanmedian(ratio) - 1)) < 0.03


def test_ctrl_c_leaves_a_consistent_partial_result(sequence, tmp_path, monkeypatch):
    paths, K, _, _ = sequence
    real = run_module._Run.add_keyframe

    def interrupt_third(self, index, *a, **kw):
        if len(self.keyframes) == 2:
            raise KeyboardInterrupt
        return real(self, index, *a, **kw)

    monkeypatch.setattr(run_module._Run, "add_keyframe", interrupt_third)
    with pytest.raises(KeyboardInterrupt):
        reconstruct(paths[:4], out=tmp_path / "out", options=_options(K))
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["interrupted"] and summary["num_keyframes"] == 2
    assert [f["status"] for f in summary["frames"]] == ["keyframe", "keyframe", "skipped", "skipped"]
    assert all("interrupted" in f["reason"] for f in summary["frames"][2:])
    stamps, _ = read_trajectory(tmp_path / "out" / "trajectory.txt")
    assert len(stamps) == 2
    assert pycolmap.Reconstruction(str(tmp_path / "out" / "colmap")).num_reg_images() == 2
    assert not (tmp_path / "out" / "fused.ply").exists()


def test_ctrl_c_in_the_sweep_keeps_the_refined_trajectory_and_the_model(sequence, tmp_path, monkeypatch):
    paths, K, _, _ = sequence

    def interrupt(*a, **kw):
        raise KeyboardInterrupt
        yield

    monkeypatch.setattr(run_module, "sweep_keyframes", interrupt)
    with pytest.raises(KeyboardInterrupt):
        reconstruct(paths[:3], out=tmp_path / "out", options=_options(K))
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["interrupted"] and summary["num_keyframes"] == 3 and summary["fusion"] is None
    assert summary["refinement"]["bundle_adjustment"]
    assert len(read_trajectory(tmp_path / "out" / "trajectory.txt")[0]) == 3
    assert pycolmap.Reconstruction(str(tmp_path / "out" / "colmap")).num_reg_images() == 3
    assert not (tmp_path / "out" / "fused.ply").exists()


@pytest.mark.slow  # a reconstruction with the sweep (about 5 s): make test-slow, run by CI
def test_pairs_skip_their_own_sweep_when_the_keyframes_are_swept_again(sequence, monkeypatch):
    """fuse_depth="sweep" sweeps every keyframe over its neighbours after the refinement: the pairs must not run the
    pipeline's two-view sweep as well (its depth was never fused); fuse_depth="network" fuses the pair's depth, so
    there the pair keeps it."""
    import fmnet.pipeline.runner as runner

    paths, K, _, _ = sequence
    calls = []
    real = runner.sweep_fused_depth

    def counted(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(runner, "sweep_fused_depth", counted)
    r = reconstruct(paths[:3], options=_options(K, refine=False))
    assert calls == [] and len(r.names) == 3
    assert r.summary["fusion"]["depth"] == ["sweep"] * 3
    reconstruct(paths[:3], options=_options(K, refine=False, fuse_depth="network"))
    assert len(calls) >= 1  # the counter sees the pair's sweep where it runs
    from fmnet.reconstruct import pair_depth

    assert pair_depth("sweep") == "network" and pair_depth("network") == "fused"
    with pytest.raises(ValueError, match="--fuse-depth"):
        pair_depth("tsdf")


@pytest.mark.slow  # two reconstructions of a rendered sequence (about 7 s): make test-slow, run by CI
def test_a_pair_whose_network_depth_is_off_in_scale_keeps_the_chain(tmp_path, monkeypatch):
    """The network's depth of a pair can be off in scale from the pair's translation (KITTI: by 10-30% from one
    driving pair to the next, docs/reconstruct.md). The chained scale must come from the keypoints both pairs
    triangulate, not from that depth's overlap with the model: with the second pair's depth 0.6x, the overlap
    alone made that step 1.66x too long. The chain must not move when one pair's network depth is rescaled."""
    from tests.fmnet.reconstruct._sequence import render_sequence

    paths, K, c2w, _ = render_sequence(tmp_path / "seq", n=4, step=0.15, size=(256, 192))
    real = run_module._Run._pair

    def chained(factor: float):
        calls = []

        def pair(self, src, tgt):
            r = real(self, src, tgt)
            calls.append(src.name)
            if len(calls) == 2:
                r.depth = r.depth * factor
            return r

        monkeypatch.setattr(run_module._Run, "_pair", pair)
        r = reconstruct(paths, options=_options(K, refine=False, fuse_depth="network"))
        assert len(r.names) == 4
        return r

    a, b = chained(1.0), chained(0.6)
    steps = [np.linalg.norm(np.diff(r.cam2world_chained[:, :3, 3], axis=0), axis=1) for r in (a, b)]
    np.testing.assert_allclose(steps[1], steps[0], rtol=0.02)
    gt = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0), axis=1)
    ratio = steps[1] / gt / (steps[1][0] / gt[0])
    assert np.abs(ratio - 1).max() < 0.15, f"chained step lengths / true ones: {np.round(ratio, 3)}"
    sources = [k["scale_source"] for k in b.summary["keyframes"]]
    assert sources[0] == "first pair" and all(s.startswith("triangulated keypoints") for s in sources[1:3])


def test_bad_inputs_fail_before_any_work(sequence, tmp_path):
    paths, K, _, _ = sequence
    with pytest.raises(ValueError, match="at least 2 frames"):
        reconstruct(paths[:1], options=_options(K))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not an fmd reconstruct result"):
        reconstruct(paths[:2], out=tmp_path / "other", options=_options(K))
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="--poses"):
        ReconstructOptions(intrinsics=K, poses="sideways")
    with pytest.raises(ValueError, match="--baseline"):
        ReconstructOptions(intrinsics=K, baseline=-1.0)
    with pytest.raises(ValueError, match="--motion-prior"):
        ReconstructOptions(intrinsics=K, motion_prior="up")


def test_motion_prior_reaches_the_pairs(sequence):
    """``motion_prior`` of the options is the pairs' pipeline option (and so ``FMD.predict``'s)."""
    from fmnet.reconstruct.run import _Run

    paths, K, _, _ = sequence
    run = _Run(list(paths[:2]), None, _options(K).replace(motion_prior="forward"), None, False)
    assert run.pipe_options.motion_prior == "forward"
    assert _Run(list(paths[:2]), None, _options(K), None, False).pipe_options.motion_prior is None


def test_refine_intrinsics_that_the_motion_does_not_fix_are_not_kept(sequence, tmp_path):
    """Three keyframes of a camera that translates without turning do not fix a focal length (it trades against
    the depth): the refined camera is refused, the given one is used and written, and the summary says why."""
    paths, K, c2w, _ = sequence
    reconstruct([paths[0], *paths[1:3]], out=tmp_path / "out", options=_options(K, refine_intrinsics=True))
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    ref = summary["refinement"]
    assert ref["bundle_adjustment"] and ref["intrinsics_refined"] is False
    assert "fx" in ref["intrinsics_rejected"] or "fy" in ref["intrinsics_rejected"], ref["intrinsics_rejected"]
    np.testing.assert_allclose(summary["K"], summary["K_given"])
    cam = pycolmap.Reconstruction(str(tmp_path / "out" / "colmap")).camera(1)
    K_given = np.array(summary["K_given"])
    np.testing.assert_allclose(np.array(cam.params) - [0, 0, 0.5, 0.5],
                               [K_given[0, 0], K_given[1, 1], K_given[0, 2], K_given[1, 2]], rtol=1e-9)
    e = evaluate_trajectory(tmp_path / "out" / "trajectory.txt", (np.arange(6.0), c2w))
    assert e.ate_rmse < 0.05 * e.gt_path_length


def test_keyframe_files_depth_writes_the_depth_and_the_same_trajectory(result, sequence, tmp_path):
    """``keyframe_files="depth"``: each keyframe folder holds only its depth (and the sweep's), poses, intrinsics and
    summary, a fraction of the bytes, while the trajectory, the model and the fused cloud are those of the full
    write."""
    from fmnet.io.outputs import WRITE_FILES
    from fmnet.reconstruct.options import KEYFRAME_FILES

    assert KEYFRAME_FILES == WRITE_FILES
    r_all, out_all = result
    paths, K, _, _ = sequence
    out = tmp_path / "lean"
    r = reconstruct([paths[0], paths[0], *paths[1:3]], out=out, options=_options(K, keyframe_files="depth"))
    for kf in sorted((out / "keyframes").iterdir()):
        names = {p.name for p in kf.iterdir()} - {"depth_sweep.npy"}  # the sweep's depth, written by reconstruct
        assert names == {"depth.npy", "intrinsics.txt", "poses.txt", "poses_tum.txt", "summary.json"}, names
        assert json.loads((kf / "summary.json").read_text())["files_written"] == "depth"
    np.testing.assert_allclose(r.cam2world, r_all.cam2world, atol=1e-9)
    np.testing.assert_allclose(read_ply(out / "fused.ply")[0], read_ply(out_all / "fused.ply")[0], atol=1e-6)
    size = sum(p.stat().st_size for p in (out / "keyframes").rglob("*") if p.is_file())
    size_all = sum(p.stat().st_size for p in (out_all / "keyframes").rglob("*") if p.is_file())
    assert size < 0.4 * size_all, (size, size_all)
    with pytest.raises(ValueError, match="keyframe-files"):
        ReconstructOptions(keyframe_files="pictures")
