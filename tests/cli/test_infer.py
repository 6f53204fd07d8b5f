"""End-to-end tests of ``fmd infer`` (in-process through ``fmnet.cli.main``) on a generated scene with a tmp
checkpoint of an untrained small FMD, plus its job, scale and error-message logic."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pycolmap
import pytest
import torch

import fmgeo
import fmnet
from fmnet.cli import main
from fmnet.cli.infer import make_jobs, predict_views, translation_scales
from fmnet.data import make_dataset
from fmnet.io import (read_depth_png16, read_flo, read_pfm, read_ply, read_poses_txt, read_tum, write_colmap_model,
                      write_image)

SIZE = (64, 32)  # every model run in this file uses this input shape (one oneDNN warm-up)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Three rendered views written as PNG files, the source first, and their K as 'fx,fy,cx,cy'."""
    folder = tmp_path_factory.mktemp("scene")
    s = make_dataset("synthetic", num_views=3, size=SIZE, seed=0, length=1)[0]
    imgs = [s["source"]] + list(s["targets"])
    paths = []
    for i, img in enumerate(imgs):
        paths.append(write_image(folder / f"frame{i:02d}.png", img.permute(1, 2, 0).numpy()))
    K = s["K"].double()
    return {"paths": paths, "folder": folder, "K": K, "T": s["T_tgt_src"].double(),
            "K_arg": f"{K[0, 0]:.6f},{K[1, 1]:.6f},{K[0, 2]:.6f},{K[1, 2]:.6f}"}


def _valid_header(ply):
    raw = ply.read_bytes()
    header = raw[:raw.index(b"end_header\n")].decode().splitlines()
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    return header, count


class TestInferEndToEnd:
    def test_pair_writes_every_file(self, scene, checkpoint, tmp_path, capsys):
        p = scene["paths"]
        rc = main(["infer", str(p[0]), str(p[1]), str(p[2]), "--intrinsics", scene["K_arg"], "--weights",
                   str(checkpoint), "--out", str(tmp_path), "--size", f"{SIZE[0]}x{SIZE[1]}", "--device", "cpu"])
        assert rc == 0
        out = tmp_path / "frame00"
        W, H = SIZE
        depth = np.load(out / "depth.npy")
        assert depth.dtype == np.float32 and depth.shape == (H, W), f"depth.npy {depth.dtype} {depth.shape}"
        assert np.isfinite(depth).all() and (depth >= 0).all()
        assert np.array_equal(read_pfm(out / "depth.pfm"), depth)
        png16 = next(out.glob("depth_div*.png"))
        d16, div = read_depth_png16(png16)
        assert np.abs(d16 - np.minimum(depth, 65535 / div)).max() <= 0.5 / div + 1e-6
        header, count = _valid_header(out / "points.ply")
        assert "format binary_little_endian 1.0" in header
        valid = int((depth > 0).sum())
        assert count == valid, f"PLY has {count} points, depth has {valid} valid pixels"
        assert read_ply(out / "points.ply")[0].shape == (valid, 3)
        names, T = read_poses_txt(out / "poses.txt")
        assert names == ["frame01.png", "frame02.png"] and T.shape == (2, 4, 4) and np.isfinite(T).all()
        assert np.isclose(np.linalg.norm(T[0, :3, 3]), 1.0), "first target's translation is not unit length"
        R = T[:, :3, :3]
        assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-5)
        stamps, c2w = read_tum(out / "poses_tum.txt")
        assert c2w.shape == (3, 4, 4) and np.allclose(c2w[1] @ T[0], np.eye(4), atol=1e-6)
        rec = pycolmap.Reconstruction(str(out / "colmap"))
        assert rec.num_images() == 3
        for i in (1, 2):
            flo = read_flo(next(out.glob(f"flow_{i}_*.flo")))
            assert flo.shape == (H, W, 2) and np.isfinite(flo).all()
        for png in ["depth_color.png", "summary.png", "source.png", "flow_1_frame01.png", "target_2_frame02.png"]:
            img = cv2.imread(str(out / png))
            assert img is not None and img.shape[0] >= H, f"{png} unreadable"
        K_written = np.loadtxt(out / "intrinsics.txt")
        assert np.allclose(K_written, scene["K"].numpy(), atol=1e-5)
        printed = capsys.readouterr().out
        assert "frame00.png" in printed and str(out) in printed

    def test_folder_sequence_baseline_and_k_file(self, scene, checkpoint, tmp_path):
        K = scene["K"].numpy()
        np.savetxt(tmp_path / "K.txt", K)
        rc = main(["infer", str(scene["folder"]), "--sequence", "--neighbours", "1", "--intrinsics",
                   str(tmp_path / "K.txt"), "--weights", str(checkpoint), "--out", str(tmp_path / "o"),
                   "--baseline", "0.25", "--quiet"])
        assert rc == 0
        folders = sorted(p.name for p in (tmp_path / "o").iterdir())
        assert folders == ["frame00", "frame01", "frame02"]
        names, T = read_poses_txt(tmp_path / "o" / "frame01" / "poses.txt")
        assert names == ["frame00.png"]
        assert np.isclose(np.linalg.norm(T[0, :3, 3]), 0.25), "--baseline did not set the translation length"
        # no --size: about the checkpoint's recorded 64x48 pixel count, multiples of 32, aspect of the 64x32 images
        assert np.load(tmp_path / "o" / "frame00" / "depth.npy").shape == (32, 64)

    def test_folder_with_named_source_and_colmap_camera(self, scene, checkpoint, tmp_path):
        W, H = SIZE
        write_colmap_model(tmp_path / "sparse" / "0", scene["K"], (W, H), np.eye(4)[None], ["frame01.png"],
                           "frame00.png", binary=True)
        rc = main(["infer", str(scene["folder"]), "--source", "frame01.png", "--colmap", str(tmp_path),
                   "--weights", str(checkpoint), "--out", str(tmp_path / "o"), "--size", "64x32", "--quiet"])
        assert rc == 0
        names, _ = read_poses_txt(tmp_path / "o" / "frame01" / "poses.txt")
        assert names == ["frame00.png", "frame02.png"]
        K = np.loadtxt(tmp_path / "o" / "frame01" / "intrinsics.txt")
        err = np.abs(K - scene["K"].numpy()).max()
        assert err < 1e-5, f"K through a COLMAP model differs by {err} (half-pixel convention?)"

    def test_resized_images_get_scaled_k(self, scene, checkpoint, tmp_path):
        """Images of another size with the same aspect are resized with --size, and K follows them."""
        for i, p in enumerate(scene["paths"][:2]):
            img = cv2.imread(str(p))
            cv2.imwrite(str(tmp_path / f"{i}.png"), cv2.resize(img, (128, 64)) if i else img)
        rc = main(["infer", str(tmp_path / "0.png"), str(tmp_path / "1.png"), "--intrinsics", scene["K_arg"],
                   "--weights", str(checkpoint), "--out", str(tmp_path / "o"), "--size", "64x32", "--quiet"])
        assert rc == 0
        assert np.allclose(np.loadtxt(tmp_path / "o" / "0" / "intrinsics.txt"), scene["K"].numpy(), atol=1e-5)


class TestInferKnownPoses:
    def _write(self, path, T):
        with open(path, "w") as f:
            for M in T:
                f.write("\n".join(" ".join(f"{x:.12f}" for x in row) for row in M.tolist()) + "\n\n")
        return path

    def _infer(self, scene, checkpoint, out, poses):
        p = scene["paths"]
        return main(["infer", str(p[0]), str(p[1]), str(p[2]), "--intrinsics", scene["K_arg"], "--weights",
                     str(checkpoint), "--out", str(out), "--size", f"{SIZE[0]}x{SIZE[1]}", "--device", "cpu",
                     "--poses", str(poses), "--quiet"])

    def test_pose_file_replaces_the_network_pose_and_sets_the_unit(self, scene, checkpoint, tmp_path, monkeypatch):
        # the untrained network's flow does not match the images (overlap below fmnet.photometric.MIN_OVERLAP),
        # which would leave every target out of the validity; this test is not about the overlap check
        monkeypatch.setattr("fmnet.pipeline.validity.MIN_OVERLAP", 0.0)
        T = scene["T"]
        assert self._infer(scene, checkpoint, tmp_path / "a", self._write(tmp_path / "p.txt", T)) == 0
        T2 = T.clone()
        T2[:, :3, 3] *= 2.0
        assert self._infer(scene, checkpoint, tmp_path / "b", self._write(tmp_path / "p2.txt", T2)) == 0
        _, written = read_poses_txt(tmp_path / "a" / "frame00" / "poses.txt")
        err = np.abs(written - T.numpy()).max()
        assert err < 1e-5, f"written poses differ from the given ones by {err}"
        da = np.load(tmp_path / "a" / "frame00" / "depth.npy")
        db = np.load(tmp_path / "b" / "frame00" / "depth.npy")
        ok = da > 0
        ratio = np.median(db[ok] / da[ok])
        assert abs(ratio - 2.0) < 1e-3, f"depth must follow the file's translation units (ratio {ratio})"

    def test_motion_prior_reaches_the_network(self, scene, tmp_path, monkeypatch):
        """``--motion-prior forward`` (the shipped weights: essential pose heads) reaches ``FMD.predict`` with
        ``--poses network`` and with the default ``auto``; a bad value is refused by the options."""
        from fmnet.model import FMD
        from fmnet.pipeline import PipelineOptions

        seen = []
        orig = FMD.predict

        def spy(self, *a, **kw):
            seen.append(kw.get("motion_prior"))
            return orig(self, *a, **kw)

        monkeypatch.setattr(FMD, "predict", spy)
        p = scene["paths"]
        for i, poses in enumerate(("network", "auto")):
            seen.clear()
            rc = main(["infer", str(p[0]), str(p[1]), "--intrinsics", scene["K_arg"], "--out", str(tmp_path / str(i)),
                       "--size", f"{SIZE[0]}x{SIZE[1]}", "--device", "cpu", "--poses", poses, "--motion-prior",
                       "forward", "--quiet"])
            assert rc == 0 and seen and set(seen) == {"forward"}, (poses, seen)
        with pytest.raises(ValueError, match="--motion-prior"):
            PipelineOptions(intrinsics=scene["K_arg"], motion_prior="backward")

    def test_derotate_reaches_the_network(self, scene, tmp_path, derotate_calls):
        """``--derotate 1`` with ``--poses network``: one ``FMD.predict(derotate=1)``, i.e. two network passes;
        with every pose given (a pose file) nothing is turned back; a bad value is refused."""
        from fmnet.pipeline import PipelineOptions

        seen = derotate_calls
        p = scene["paths"]
        given = str(self._write(tmp_path / "given.txt", scene["T"][:1]))
        for name, poses, expected in (("net", "network", [1, 0, 0]), ("file", given, [0])):
            seen.clear()
            rc = main(["infer", str(p[0]), str(p[1]), "--intrinsics", scene["K_arg"], "--out",
                       str(tmp_path / name), "--size", f"{SIZE[0]}x{SIZE[1]}", "--device", "cpu", "--poses", poses,
                       "--derotate", "1", "--quiet"])
            assert rc == 0 and seen == expected, (poses, seen)
            assert (tmp_path / name / "frame00" / "depth.npy").is_file()
        with pytest.raises(ValueError, match="--derotate"):
            PipelineOptions(intrinsics=scene["K_arg"], derotate=-1)

    def test_rotation_sigma_only_for_the_networks_poses(self, scene, tmp_path):
        """summary.json gives the network's ``rotation_sigma_deg`` for the targets whose pose is the network's,
        and none where the pose came from a file."""
        import json

        p = scene["paths"]
        given = str(self._write(tmp_path / "given.txt", scene["T"][:1]))
        for name, poses in (("net", "network"), ("file", given)):
            rc = main(["infer", str(p[0]), str(p[1]), "--intrinsics", scene["K_arg"], "--out", str(tmp_path / name),
                       "--size", f"{SIZE[0]}x{SIZE[1]}", "--device", "cpu", "--poses", poses, "--quiet"])
            assert rc == 0
            entry = json.loads((tmp_path / name / "frame00" / "summary.json").read_text())["per_target"][0]
            if poses == "network":
                assert entry["pose_source"] == "network" and 0.0 < entry["rotation_sigma_deg"] < 180.0, entry
            else:
                assert "rotation_sigma_deg" not in entry, entry

    def test_pose_file_errors(self, scene, checkpoint, tmp_path, caplog):
        one = self._write(tmp_path / "one.txt", scene["T"][:1])
        with caplog.at_level(logging.ERROR):
            assert self._infer(scene, checkpoint, tmp_path / "c", one) == 2
        assert "1 pose(s) for 2 target(s)" in caplog.text
        caplog.clear()
        with caplog.at_level(logging.ERROR):
            assert self._infer(scene, checkpoint, tmp_path / "d", tmp_path / "missing.txt") == 2
        assert "missing.txt" in caplog.text


class TestInferErrors:
    def _run(self, args, caplog):
        with caplog.at_level(logging.ERROR):
            rc = main(["infer", *args])
        return rc, caplog.text

    def test_different_sizes_refused(self, scene, checkpoint, tmp_path, caplog):
        big = cv2.resize(cv2.imread(str(scene["paths"][1])), (192, 128))
        cv2.imwrite(str(tmp_path / "big.png"), big)
        rc, text = self._run([str(scene["paths"][0]), str(tmp_path / "big.png"), "--intrinsics", scene["K_arg"],
                              "--weights", str(checkpoint), "--out", str(tmp_path / "o")], caplog)
        assert rc == 2 and "frame00.png 64x32, big.png 192x128" in text and "--size" in text

    def test_missing_image_and_bad_intrinsics(self, scene, checkpoint, tmp_path, caplog):
        rc, text = self._run([str(scene["paths"][0]), str(tmp_path / "nope.png"), "--intrinsics", scene["K_arg"],
                              "--out", str(tmp_path)], caplog)
        assert rc == 2 and "nope.png" in text and "does not exist" in text
        (tmp_path / "K.txt").write_text("1 2 3\n")
        rc, text = self._run([str(p) for p in scene["paths"][:2]] + ["--intrinsics", str(tmp_path / "K.txt"),
                                                                     "--out", str(tmp_path)], caplog)
        assert rc == 2 and "K.txt" in text and "3 numbers" in text

    def test_unreadable_image(self, scene, tmp_path, caplog):
        (tmp_path / "broken.png").write_bytes(b"\x89PNG garbage")
        rc, text = self._run([str(scene["paths"][0]), str(tmp_path / "broken.png"), "--intrinsics", "1,1,1,1",
                              "--weights", "unused.pt", "--out", str(tmp_path)], caplog)
        assert rc == 2 and "broken.png" in text and "not a readable image" in text

    def test_missing_weights_named(self, scene, tmp_path, caplog):
        rc, text = self._run([str(p) for p in scene["paths"][:2]] + ["--intrinsics", scene["K_arg"], "--weights",
                                                                     str(tmp_path / "w.pt"), "--out", str(tmp_path)],
                             caplog)
        assert rc == 2 and "w.pt" in text

    def test_option_misuse(self, scene, tmp_path, caplog):
        base = [str(p) for p in scene["paths"][:2]] + ["--intrinsics", scene["K_arg"], "--out", str(tmp_path)]
        rc, text = self._run(base + ["--neighbours", "3"], caplog)
        assert rc == 2 and "--neighbours only applies with --sequence" in text
        rc, text = self._run(base + ["--baseline", "-1"], caplog)
        assert rc == 2 and "--baseline" in text

    def test_help_has_examples(self, capsys):
        with pytest.raises(SystemExit):
            main(["infer", "--help"])
        assert "examples:" in capsys.readouterr().out


class TestMakeJobs:
    def test_sequence_neighbours(self, scene):
        jobs = make_jobs([str(scene["folder"])], sequence=True, neighbours=2)
        got = [(s.name, [t.name for t in ts]) for s, ts in jobs]
        assert got == [("frame00.png", ["frame01.png", "frame02.png"]),
                       ("frame01.png", ["frame00.png", "frame02.png"]),
                       ("frame02.png", ["frame01.png", "frame00.png"])]

    def test_glob(self, scene):
        jobs = make_jobs([str(scene["folder"])], pattern="frame0[12].png")
        assert [(s.name, [t.name for t in ts]) for s, ts in jobs] == [("frame01.png", ["frame02.png"])]
        with pytest.raises(ValueError, match="--glob"):
            make_jobs([str(p) for p in scene["paths"]], pattern="*.png")

    def test_bad(self, scene, tmp_path):
        with pytest.raises(ValueError, match="at least two"):
            make_jobs([str(scene["paths"][0])])
        with pytest.raises(ValueError, match="more than once"):
            make_jobs([str(scene["paths"][0]), str(scene["paths"][0])])
        with pytest.raises(ValueError, match="not an image of"):
            make_jobs([str(scene["folder"])], source="other.png")
        with pytest.raises(ValueError, match="--neighbours"):
            make_jobs([str(scene["folder"])], sequence=True, neighbours=0)


class TestTranslationScales:
    @pytest.mark.parametrize("s_true", [0.3, 2.5])
    def test_recovers_scale_of_rigid_flow(self, s_true):
        H, W = 24, 32
        K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]], dtype=torch.float64)
        depth = 2.0 + torch.rand(1, H, W, dtype=torch.float64)
        R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.02, -0.05, 0.01]], dtype=torch.float64))
        t = torch.nn.functional.normalize(torch.tensor([[0.5, 0.1, 0.2]], dtype=torch.float64), dim=1)
        X = fmgeo.unproject_depth(depth[None], K[None])[0].reshape(3, -1)
        x = K @ (R[0] @ X + s_true * t[0, :, None])
        flow = (x[:2] / x[2:] - fmgeo.pixel_grid(H, W, dtype=torch.float64).reshape(2, -1)).reshape(1, 2, H, W)
        s = translation_scales(depth, flow, K, R, t)
        assert abs(float(s[0]) - s_true) < 1e-6 * s_true, f"scale {float(s[0])} vs {s_true}"

    def test_degenerate_gives_one(self):
        s = translation_scales(torch.zeros(1, 8, 8), torch.zeros(1, 2, 8, 8), torch.eye(3), torch.eye(3)[None],
                               torch.tensor([[1.0, 0, 0]]))
        assert torch.equal(s, torch.ones(1, dtype=torch.float64))


class TestPredictViews:
    def test_scales_and_shapes(self, checkpoint):
        model = fmnet.load(checkpoint)
        K = torch.tensor([[40.0, 0, 31.5], [0, 40.0, 15.5], [0, 0, 1]])
        depth, flows, T = predict_views(model, torch.rand(3, 32, 64), torch.rand(2, 3, 32, 64), K, baseline=2.0)
        assert depth.shape == (1, 32, 64) and flows.shape == (2, 2, 32, 64) and T.shape == (2, 4, 4)
        assert np.isclose(float(T[0, :3, 3].norm()), 2.0) and torch.isfinite(depth).all()
