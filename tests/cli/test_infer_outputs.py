"""``fmd infer`` outputs a user can trust: full resolution, a COLMAP model that round-trips, atomic folders,
one-line failures that leave nothing half-written, and degenerate motion flagged (issue 12)."""

from __future__ import annotations

import errno
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch

import fmnet
from fmnet.cli import main
from fmnet.data import make_dataset
from fmnet.io import read_flo, read_poses_txt, write_colmap_model, write_image

NET = (64, 32)  # network size of every run here (as in test_infer.py: one oneDNN warm-up)
DISK = (128, 64)  # the images on disk: outputs must come back at this size


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Three rendered views at 128x64 on disk and their K (pixels of the files) as 'fx,fy,cx,cy'."""
    folder = tmp_path_factory.mktemp("scene")
    s = make_dataset("synthetic", num_views=3, size=DISK, seed=0, length=1)[0]
    paths = [write_image(folder / f"frame{i:02d}.png", img.permute(1, 2, 0).numpy())
             for i, img in enumerate([s["source"], *s["targets"]])]
    K = s["K"].double()
    return {"paths": paths, "folder": folder, "K": K,
            "K_arg": f"{K[0, 0]:.9f},{K[1, 1]:.9f},{K[0, 2]:.9f},{K[1, 2]:.9f}"}


def _infer(scene, checkpoint, out, *extra, images=None, camera=None):
    images = [str(p) for p in (images or scene["paths"])]
    camera = camera or ["--intrinsics", scene["K_arg"]]
    return main(["infer", *images, *camera, "--weights", str(checkpoint), "--out", str(out), "--size",
                 f"{NET[0]}x{NET[1]}", "--device", "cpu", "--quiet", *extra])


def _hidden(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


class TestFullResolution:
    def test_maps_camera_and_points_at_the_images_size(self, scene, checkpoint, tmp_path, monkeypatch):
        # the untrained network's flow does not match the images (overlap below fmnet.photometric.MIN_OVERLAP),
        # which would leave every target out of the validity; this test is not about the overlap check
        monkeypatch.setattr("fmnet.pipeline.validity.MIN_OVERLAP", 0.0)
        assert _infer(scene, checkpoint, tmp_path) == 0
        out = tmp_path / "frame00"
        W, H = DISK
        depth = np.load(out / "depth.npy")
        assert depth.shape == (H, W), f"depth.npy is {depth.shape}, the images are {H}x{W}"
        assert read_flo(out / "flow_1_frame01.flo").shape == (H, W, 2)
        for png in ("source.png", "depth_color.png", "flow_2_frame02.png", "target_1_frame01.png"):
            assert cv2.imread(str(out / png)).shape[:2] == (H, W), png
        assert np.allclose(np.loadtxt(out / "intrinsics.txt"), scene["K"].numpy(), atol=1e-6)
        summary = json.loads((out / "summary.json").read_text())
        assert summary["complete"] and summary["image_size"] == [W, H] and summary["network_size"] == list(NET)
        assert abs(summary["valid_fraction"] - float((depth > 0).mean())) < 1e-6
        assert sorted(summary["files"]) == sorted(str(p.relative_to(out)) for p in out.rglob("*")
                                                  if p.is_file() and p.name != "summary.json")
        rec = pycolmap.Reconstruction(str(out / "colmap"))
        cam = rec.cameras[1]
        assert (cam.width, cam.height) == (W, H), "the COLMAP camera must have the size of the images it names"
        K = scene["K"].numpy()
        assert np.allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], atol=1e-6)
        assert rec.num_points3D() == summary["colmap_points"] > 0
        src = next(im for im in rec.images.values() if im.name == "frame00.png")
        for p2d in list(src.points2D)[:50]:  # a source observation is the point's projection (COLMAP pixels)
            X = rec.points3D[p2d.point3D_id].xyz
            assert np.allclose(cam.img_from_cam(X / X[2]), p2d.xy, atol=1e-3)
        assert all(len(p.track.elements) >= 2 for p in rec.points3D.values()), "a track of one view"
        error = rec.compute_mean_reprojection_error()  # tracks the written cameras explain (issue 23)
        assert error < 2.0, f"mean reprojection error {error:.2f} px"


class TestColmapRoundTrip:
    def test_fmd_colmap_fmd(self, scene, checkpoint, tmp_path):
        """fmd -> COLMAP model -> fmd --colmap and --poses: the same camera and the same poses come back."""
        assert _infer(scene, checkpoint, tmp_path / "a") == 0
        model = tmp_path / "a" / "frame00" / "colmap"
        _, T_a = read_poses_txt(tmp_path / "a" / "frame00" / "poses.txt")
        assert _infer(scene, checkpoint, tmp_path / "b", "--poses", str(model),
                      camera=["--colmap", str(model)]) == 0
        out_b = tmp_path / "b" / "frame00"
        assert np.allclose(np.loadtxt(out_b / "intrinsics.txt"), scene["K"].numpy(), atol=1e-6)
        _, T_b = read_poses_txt(out_b / "poses.txt")
        err = np.abs(T_b - T_a).max()
        assert err < 1e-6, f"poses through the COLMAP model differ by {err}"
        assert json.loads((out_b / "summary.json").read_text())["poses_from"] == "colmap"
        # the same model through pycolmap: cam_from_world of each target is T_tgt_src (world = source camera)
        rec = pycolmap.Reconstruction(str(model))
        for name, M in zip(["frame01.png", "frame02.png"], T_a):
            im = next(i for i in rec.images.values() if i.name == name)
            assert np.allclose(np.asarray(im.cam_from_world().matrix()), M[:3], atol=1e-6)

    def test_sequence_with_colmap_poses(self, scene, checkpoint, tmp_path):
        T = np.eye(4)[None].repeat(2, 0)
        T[0, :3, 3], T[1, :3, 3] = [0.2, 0, 0], [0.4, 0.1, 0]
        write_colmap_model(tmp_path / "m", scene["K"], DISK, T, ["frame01.png", "frame02.png"], "frame00.png")
        assert _infer(scene, checkpoint, tmp_path / "o", "--sequence", "--neighbours", "1", "--poses",
                      str(tmp_path / "m"), images=[scene["folder"]]) == 0
        _, T1 = read_poses_txt(tmp_path / "o" / "frame01" / "poses.txt")  # frame01 -> frame00
        assert np.allclose(T1[0, :3, 3], [-0.2, 0, 0], atol=1e-9)

    def test_camera_size_mismatch_refused_by_every_reader(self, scene, checkpoint, tmp_path, caplog):
        # the bug of issue 12: a model holding the network-size camera but naming the full-size files
        model = tmp_path / "proj" / "sparse" / "0"
        write_colmap_model(model, scene["K"] * 0.5, (64, 32), np.eye(4)[None], ["frame01.png"], "frame00.png")
        with caplog.at_level(logging.ERROR):
            assert _infer(scene, checkpoint, tmp_path / "o", camera=["--colmap", str(model)]) == 2
        assert "64x32" in caplog.text and "128x64" in caplog.text
        caplog.clear()
        with caplog.at_level(logging.ERROR):
            assert _infer(scene, checkpoint, tmp_path / "o", "--poses", str(model),
                          images=scene["paths"][:2]) == 2
        assert "64x32" in caplog.text and "128x64" in caplog.text
        assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
        from fmnet.data.colmap import frames_from_colmap

        with pytest.raises(ValueError, match="64x32.*128x64"):
            frames_from_colmap(model, scene["folder"])

    def test_missing_image_in_pose_model(self, scene, checkpoint, tmp_path, caplog):
        write_colmap_model(tmp_path / "m", scene["K"], DISK, np.eye(4)[None], ["other.png"], "frame00.png")
        with caplog.at_level(logging.ERROR):
            assert _infer(scene, checkpoint, tmp_path / "o", "--poses", str(tmp_path / "m"),
                          images=scene["paths"][:2]) == 2
        assert "no image named frame01.png" in caplog.text


class TestAtomicOutputs:
    def test_rerun_replaces_the_folder(self, scene, checkpoint, tmp_path):
        assert _infer(scene, checkpoint, tmp_path) == 0
        out = tmp_path / "frame00"
        (out / "depth_div1.png").write_bytes(b"stale")  # a file of an older run with another divisor
        assert _infer(scene, checkpoint, tmp_path, images=scene["paths"][:2]) == 0
        names = {p.name for p in out.iterdir()}
        assert not any(n.startswith(("flow_2", "target_2")) for n in names), names
        assert "depth_div1.png" not in names and len([n for n in names if n.startswith("depth_div")]) == 1
        assert _hidden(tmp_path) == [], "temporary folders left behind"

    def test_refuses_to_replace_a_folder_that_is_not_a_result(self, scene, checkpoint, tmp_path, caplog):
        (tmp_path / "frame00").mkdir()
        (tmp_path / "frame00" / "holiday.jpg").write_bytes(b"precious")
        with caplog.at_level(logging.ERROR):
            assert _infer(scene, checkpoint, tmp_path) == 2
        assert "not an fmd result" in caplog.text
        assert (tmp_path / "frame00" / "holiday.jpg").read_bytes() == b"precious"

    @pytest.mark.parametrize("fault", ["disk full", "ctrl-c", "sigterm"])
    def test_fault_while_writing_leaves_the_old_result(self, scene, checkpoint, tmp_path, monkeypatch, caplog, fault):
        assert _infer(scene, checkpoint, tmp_path) == 0
        before = (tmp_path / "frame00" / "depth.npy").read_bytes()
        import fmnet.io.outputs as outputs

        def broken(path, image):
            with open(path, "wb") as fh:
                fh.write(b"Pf\n" + b"\0" * 100)  # a truncated file, as a full disk leaves it
            if fault == "ctrl-c":
                raise KeyboardInterrupt
            if fault == "sigterm":
                import os
                import signal

                os.kill(os.getpid(), signal.SIGTERM)
            raise OSError(errno.ENOSPC, "No space left on device", str(path))

        monkeypatch.setattr(outputs, "write_pfm", broken)
        with caplog.at_level(logging.ERROR):
            rc = _infer(scene, checkpoint, tmp_path, images=scene["paths"][:2])
        assert rc == {"ctrl-c": 130, "sigterm": 143}.get(fault, 2)
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errors) == 1 and "\n" not in errors[0].getMessage(), caplog.text
        assert {"disk full": "disk is full", "ctrl-c": "interrupted", "sigterm": "SIGTERM"}[fault] in caplog.text
        assert (tmp_path / "frame00" / "depth.npy").read_bytes() == before, "the earlier result was damaged"
        assert (tmp_path / "frame00" / "flow_2_frame02.flo").is_file(), "the earlier result is incomplete"
        assert _hidden(tmp_path) == [], "a half-written folder was left behind"

    def test_dot_stems_never_replace_the_out_folder(self, scene, checkpoint, tmp_path, caplog):
        """A source named '..png' (stem '.') or '...png' (stem '..') with --out its own folder (issue 23)."""
        images = tmp_path / "images"
        images.mkdir()
        dot = images / "..png"
        dot.write_bytes(scene["paths"][0].read_bytes())
        other = images / "b.png"
        other.write_bytes(scene["paths"][1].read_bytes())
        (images / "notes_important.txt").write_text("precious")
        (images / "raw").mkdir()
        (images / "raw" / "poses.txt").write_text("mine")
        (images / "depth.npy").write_text("mine too")  # a marker file does not make a folder a result
        assert _infer(scene, checkpoint, images, images=[dot, other]) == 0
        assert (images / "notes_important.txt").read_text() == "precious"
        assert (images / "raw" / "poses.txt").read_text() == "mine" and dot.is_file() and other.is_file()
        assert json.loads((images / "source" / "summary.json").read_text())["source"] == "..png"
        (images / "...png").write_bytes(dot.read_bytes())
        assert _infer(scene, checkpoint, images / "raw", images=[images / "...png", other]) == 0
        assert (images / "raw" / "source" / "summary.json").is_file() and (images / "b.png").is_file()
        assert sorted(_hidden(images)) == ["...png", "..png"] and _hidden(images / "raw") == []

    def test_repeated_stems_get_one_folder_each(self, scene, checkpoint, tmp_path):
        frames = tmp_path / "frames"
        frames.mkdir()
        for name, src in (("x.png", 0), ("x.jpg", 1), ("x_2.png", 2)):
            (frames / name).write_bytes(scene["paths"][src].read_bytes() if name.endswith(".png") else
                                        cv2.imencode(".jpg", cv2.imread(str(scene["paths"][src])))[1].tobytes())
        assert _infer(scene, checkpoint, tmp_path / "o", "--sequence", images=[frames]) == 0
        sources = {p.name: json.loads((p / "summary.json").read_text())["source"] for p in (tmp_path / "o").iterdir()}
        assert sources == {"x": "x.jpg", "x_3": "x.png", "x_2": "x_2.png"}, sources  # natural order: x.jpg first

    def test_a_folder_with_only_a_depth_npy_is_not_replaced(self, scene, checkpoint, tmp_path, caplog):
        (tmp_path / "frame00" / "raw").mkdir(parents=True)
        (tmp_path / "frame00" / "depth.npy").write_bytes(b"mine")
        (tmp_path / "frame00" / "raw" / "scan.bin").write_bytes(b"precious")
        with caplog.at_level(logging.ERROR):
            assert _infer(scene, checkpoint, tmp_path) == 2
        assert "not an fmd result" in caplog.text
        assert (tmp_path / "frame00" / "raw" / "scan.bin").read_bytes() == b"precious"

    def test_bad_frame_refused_before_anything_is_written(self, scene, checkpoint, tmp_path, caplog):
        frames = tmp_path / "frames"
        frames.mkdir()
        for i in range(8):
            (frames / f"f{i}.png").write_bytes(scene["paths"][i % 3].read_bytes())
        (frames / "f7.png").write_bytes(b"\x89PNG broken")
        with caplog.at_level(logging.ERROR):
            assert _infer(scene, checkpoint, tmp_path / "o", "--sequence", images=[frames]) == 2
        assert "f7.png" in caplog.text
        assert not (tmp_path / "o").exists(), "folders were written before the bad frame was found"


class TestOneLineFailures:
    @pytest.mark.parametrize("content", [b"", b"\x07" * 999])
    def test_bad_weights(self, scene, tmp_path, caplog, content):
        bad = tmp_path / "w.pt"
        bad.write_bytes(content)
        for cmd in (["infer", *map(str, scene["paths"][:2]), "--intrinsics", scene["K_arg"], "--out",
                     str(tmp_path / "o"), "--weights", str(bad)],
                    ["demo", "--weights", str(bad), "--out", str(tmp_path / "d"), "--no-classic"],
                    ["eval", "--format", "synthetic", "--limit", "1", "--weights", str(bad)]):
            caplog.clear()
            with caplog.at_level(logging.ERROR):
                assert main([*cmd, "--quiet"]) == 2, cmd[0]
            assert "w.pt" in caplog.text and "weights_only" not in caplog.text, caplog.text

    def test_bad_out(self, scene, checkpoint, tmp_path, caplog):
        (tmp_path / "file").write_text("x")
        for out in (tmp_path / "file", "/dev/null", tmp_path / "file" / "sub"):
            caplog.clear()
            with caplog.at_level(logging.ERROR):
                assert _infer(scene, checkpoint, out) == 2, out
            assert "--out" in caplog.text or "Not a directory" in caplog.text, caplog.text

    def test_unwritable_out(self, scene, checkpoint, tmp_path, caplog):
        """A folder this process cannot write into: refused before the model runs, one line, exit 2."""
        import os

        if hasattr(os, "geteuid") and os.geteuid() == 0:  # root ignores permission bits: a kernel folder refuses
            out = Path("/sys/fmd-unwritable-out")
            if not Path("/sys").is_dir():
                pytest.skip("running as root without /sys: no unwritable folder to try")
        else:
            ro = tmp_path / "ro"
            ro.mkdir()
            ro.chmod(0o555)
            out = ro / "out"
        try:
            with caplog.at_level(logging.ERROR):
                assert _infer(scene, checkpoint, out) == 2
            assert "not a writable folder" in caplog.text and len(caplog.records) == 1, caplog.text
            assert not out.exists()
        finally:
            if out.parent != Path("/sys"):
                out.parent.chmod(0o755)

    def test_huge_and_tiny_sizes(self, scene, checkpoint, tmp_path, caplog):
        base = ["infer", *map(str, scene["paths"][:2]), "--intrinsics", scene["K_arg"], "--weights",
                str(checkpoint), "--out", str(tmp_path / "o"), "--quiet"]
        with caplog.at_level(logging.ERROR):
            assert main(base + ["--size", "100000x100000"]) == 2
        assert "GiB" in caplog.text
        caplog.clear()
        with caplog.at_level(logging.ERROR):
            assert main(base + ["--size", "1x1"]) == 2
        assert "at least 32" in caplog.text
        tiny = write_image(tmp_path / "tiny.png", np.zeros((8, 8, 3), np.uint8))
        caplog.clear()
        with caplog.at_level(logging.ERROR):
            assert main(["infer", str(tiny), str(scene["paths"][0]), *base[3:]]) == 2
        assert "too small" in caplog.text and not (tmp_path / "o").exists()

    @pytest.mark.parametrize("k, message", [("1e-9,1e-9,63.5,31.5", "field of view"),
                                            ("100,100,-5000,31.5", "principal point")])
    def test_implausible_intrinsics(self, scene, checkpoint, tmp_path, caplog, k, message):
        with caplog.at_level(logging.ERROR):
            assert _infer(scene, checkpoint, tmp_path, camera=["--intrinsics", k]) == 2
        assert message in caplog.text

    def test_unusual_intrinsics_warn(self, scene, checkpoint, tmp_path, caplog):
        with caplog.at_level(logging.WARNING):
            assert _infer(scene, checkpoint, tmp_path, images=scene["paths"][:2],
                          camera=["--intrinsics", "100,100,200,31.5"]) == 0
        assert "principal point is outside the image" in caplog.text


class TestDegenerateMotion:
    def test_copy_of_the_source_is_flagged_and_invalid(self, scene, checkpoint, tmp_path, caplog):
        copy = tmp_path / "copy.png"
        copy.write_bytes(scene["paths"][0].read_bytes())
        with caplog.at_level(logging.WARNING):
            assert _infer(scene, checkpoint, tmp_path / "o", images=[scene["paths"][0], copy]) == 0
        out = tmp_path / "o" / "frame00"
        summary = json.loads((out / "summary.json").read_text())
        assert summary["usable_parallax"] is False and summary["warnings"], summary
        assert summary["per_target"][0]["identical_to_source"] is True
        assert not (np.load(out / "depth.npy") > 0).any(), "depth of a zero-baseline pair must be invalid (0)"
        assert "no usable parallax" in caplog.text


def test_colmap_model_with_a_missing_rig_is_one_line(scene, tmp_path, caplog):
    """Issue 23: an image whose camera / rig the model lacks (pycolmap's IndexError) is one line, exit 2."""
    model = tmp_path / "sparse"
    model.mkdir()
    (model / "cameras.txt").write_text("1 PINHOLE 128 64 100 100 64 32\n")
    (model / "images.txt").write_text("1 1 0 0 0 0 0 0 7 frame00.png\n\n2 1 0 0 0 0.1 0 0 1 frame01.png\n\n")
    (model / "points3D.txt").write_text("")
    with caplog.at_level(logging.ERROR):
        assert main(["infer", *map(str, scene["paths"][:2]), "--colmap", str(model), "--out", str(tmp_path / "o"),
                     "--quiet"]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "Rig with ID 7" in errors[0] and "sparse" in errors[0], errors
