"""The inference pipeline from Python (``fmnet.run_pipeline``), without the command line: results in memory, files
only with ``out`` (atomic, ``summary.json`` last), inputs refused before the model loads, known poses.

Same fixtures as tests/cli/test_infer.py: a tmp checkpoint of an untrained small FMD and a rendered 64x32 scene."""

from __future__ import annotations

import json
import logging
import subprocess
import sys

import numpy as np
import pytest
import torch

import fmnet
import fmnet.io.outputs
import fmnet.train.export
from fmnet.data import make_dataset
from fmnet.io import read_poses_txt, write_image
from fmnet.pipeline import PipelineOptions, SourceResult, iter_pipeline, run_pipeline

SIZE = (64, 32)  # every model run here uses this input shape (one oneDNN warm-up)


@pytest.fixture(scope="module")
def model(checkpoint):
    return fmnet.load(checkpoint)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Three rendered views as PNG files in a folder of their own, the source first, and their K and poses."""
    folder = tmp_path_factory.mktemp("scene")
    s = make_dataset("synthetic", num_views=3, size=SIZE, seed=0, length=1)[0]
    paths = [write_image(folder / f"frame{i:02d}.png", img.permute(1, 2, 0).numpy())
             for i, img in enumerate([s["source"], *s["targets"]])]
    K = s["K"].double()
    return {"paths": paths, "folder": folder, "K": K, "T": s["T_tgt_src"].double(),
            "fxfycxcy": (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))}


def _options(scene, checkpoint, **kw):
    return PipelineOptions(intrinsics=scene["fxfycxcy"], weights=checkpoint, size=SIZE, device="cpu", **kw)


@pytest.fixture
def no_model_load(monkeypatch):
    """Fails the test if the pipeline loads a model."""
    def refuse(*args, **kwargs):
        raise AssertionError("the model was loaded")

    import fmnet.model

    monkeypatch.setattr(fmnet.model, "load_any_model", refuse)
    monkeypatch.setattr(fmnet.train.export, "load_any_model", refuse)  # the re-export, still imported from there


class TestInMemory:
    def test_folder_in_results_out_nothing_written(self, scene, checkpoint, model, no_model_load):
        before = sorted(p.name for p in scene["folder"].iterdir())
        results = run_pipeline(scene["folder"], options=_options(scene, checkpoint), model=model)
        assert sorted(p.name for p in scene["folder"].iterdir()) == before, "files were written without out"
        assert len(results) == 1 and isinstance(results[0], SourceResult)
        r = results[0]
        W, H = SIZE
        assert r.source.name == "frame00.png" and [p.name for p in r.targets] == ["frame01.png", "frame02.png"]
        assert r.name == "frame00" and r.folder is None and r.files is None
        assert r.depth.shape == (1, H, W) and r.valid.shape == (1, H, W) and r.valid.dtype == torch.bool
        assert r.flows.shape == (2, 2, H, W) and r.T_tgt_src.shape == (2, 4, 4)
        assert r.T_tgt_src.dtype == torch.float64 and r.K.dtype == torch.float64
        assert torch.allclose(r.K, scene["K"], atol=1e-9)
        assert (r.depth[~r.valid] == 0).all() and (r.depth[r.valid] > 0).all(), "depth must be 0 where invalid"
        assert abs(float(r.T_tgt_src[0, :3, 3].norm()) - 1.0) < 1e-9, "the first translation is the unit"
        assert r.image_size == SIZE and r.network_size == SIZE
        assert r.poses_from == "auto" and r.unit == "unit-length translation"
        assert len(r.pose_sources) == 2 and set(r.pose_sources) <= {"classic", "joint", "network"}
        assert all(0.0 <= c <= 1.0 for c in r.pose_confidences)
        assert [t["name"] for t in r.summary["per_target"]] == ["frame01.png", "frame02.png"]
        assert len(r.rotation_deg) == 2 and np.isfinite(r.median_depth) == bool(r.valid.any())

    def test_loads_the_weights_and_matches_a_given_model(self, scene, checkpoint, model):
        opts = _options(scene, checkpoint, precision="fp32")
        [loaded] = run_pipeline([str(p) for p in scene["paths"]], options=opts)
        [given] = run_pipeline(scene["paths"], options=opts, model=model)
        assert torch.equal(loaded.depth, given.depth) and torch.equal(loaded.T_tgt_src, given.T_tgt_src)

    def test_sequence_one_result_per_source(self, scene, checkpoint, model):
        opts = _options(scene, checkpoint, sequence=True, neighbours=1, baseline=0.25)
        results = list(iter_pipeline(scene["folder"], options=opts, model=model))
        assert [(r.source.name, [t.name for t in r.targets]) for r in results] == [
            ("frame00.png", ["frame01.png"]), ("frame01.png", ["frame00.png"]), ("frame02.png", ["frame01.png"])]
        for r in results:
            assert abs(float(r.T_tgt_src[0, :3, 3].norm()) - 0.25) < 1e-9 and r.unit == "metre"

    def test_numbers_matrix_and_string_give_the_same_camera(self, scene, checkpoint, model):
        fx, fy, cx, cy = scene["fxfycxcy"]
        runs = [run_pipeline(scene["paths"][:2], options=_options(scene, checkpoint).replace(intrinsics=k),
                             model=model)[0]
                for k in (scene["K"].numpy(), f"{fx!r},{fy!r},{cx!r},{cy!r}")]
        for r in runs:
            assert torch.allclose(r.K, scene["K"], atol=1e-12)

    def test_copy_of_the_source_warns_through_logging(self, scene, checkpoint, model, tmp_path, caplog):
        copy = tmp_path / "copy.png"
        copy.write_bytes(scene["paths"][0].read_bytes())
        with caplog.at_level(logging.WARNING, logger="fmnet.pipeline"):
            [r] = run_pipeline([scene["paths"][0], copy], options=_options(scene, checkpoint), model=model)
        assert r.summary["usable_parallax"] is False and r.summary["per_target"][0]["identical_to_source"]
        assert r.warnings and all(w in caplog.text for w in r.warnings)
        assert not r.valid.any() and not (r.depth > 0).any()


class TestFiles:
    def test_out_writes_atomically_summary_last(self, scene, checkpoint, model, tmp_path, monkeypatch):
        out = tmp_path / "out"
        seen = {}
        write_summary = fmnet.io.outputs.write_summary

        def spy(path, *args, **kwargs):  # summary.png: the last picture before summary.json
            seen["summary_json_before_pictures_done"] = (path.parent / "summary.json").exists()
            seen["result_in_place_while_writing"] = (out / "frame00").exists()
            return write_summary(path, *args, **kwargs)

        monkeypatch.setattr(fmnet.io.outputs, "write_summary", spy)
        [r] = run_pipeline(scene["paths"], out=out, options=_options(scene, checkpoint), model=model)
        assert seen == {"summary_json_before_pictures_done": False, "result_in_place_while_writing": False}
        assert r.folder == out / "frame00" and r.files["summary_json"] == r.folder / "summary.json"
        files = [p for p in r.folder.rglob("*") if p.is_file()]
        last = max(files, key=lambda p: p.stat().st_mtime_ns)
        assert last.stat().st_mtime_ns == (r.folder / "summary.json").stat().st_mtime_ns
        assert [p.name for p in out.iterdir()] == ["frame00"], "temporary folders left behind"
        summary = json.loads((r.folder / "summary.json").read_text())
        assert summary["complete"] and summary["poses_from"] == "auto"
        assert all("pose_source" in t and "confidence" in t for t in summary["per_target"])
        assert summary["per_target"] == json.loads(json.dumps(r.summary["per_target"]))
        assert abs(summary["valid_fraction"] - r.valid_fraction) < 1e-6
        assert np.array_equal(np.load(r.folder / "depth.npy"), r.depth[0].numpy()), "file and memory differ"
        _, T = read_poses_txt(r.folder / "poses.txt")
        assert np.allclose(T, r.T_tgt_src.numpy(), atol=1e-9)


class TestRefusedBeforeTheModelLoads:
    @pytest.mark.parametrize("case, message", [
        ("broken image", "broken.png"), ("sizes", "different sizes"), ("one image", "at least two images"),
        ("no camera", "no camera"), ("far principal point", "principal point"), ("pose count", r"1 pose\(s\) for 2"),
        ("out is a file", "--out")])
    def test_value_error_names_the_problem(self, scene, checkpoint, tmp_path, no_model_load, case, message):
        images, opts, out = list(scene["paths"]), _options(scene, checkpoint), tmp_path / "out"
        if case == "broken image":
            (tmp_path / "broken.png").write_bytes(b"\x89PNG broken")
            images[2] = tmp_path / "broken.png"
        elif case == "sizes":
            write_image(tmp_path / "big.png", np.zeros((64, 96, 3), np.uint8))
            images[2] = tmp_path / "big.png"
            opts = opts.replace(size=None)
        elif case == "one image":
            images = images[:1]
        elif case == "no camera":
            opts = opts.replace(intrinsics=None)
        elif case == "far principal point":
            opts = opts.replace(intrinsics=(50.0, 50.0, -5000.0, 15.5))
        elif case == "pose count":
            opts = opts.replace(poses=scene["T"][:1].numpy())
        elif case == "out is a file":
            out.write_text("x")
        with pytest.raises(ValueError, match=message):
            iter_pipeline(images, out=out, options=opts)  # raised on the call, before any source runs
        assert not out.exists() or out.is_file() or not any(out.iterdir()), "something was written"

    def test_bad_options_refused_when_built(self):
        with pytest.raises(ValueError, match="--baseline must be a positive length"):
            PipelineOptions(baseline=-1.0)
        with pytest.raises(ValueError, match="--neighbours only applies with --sequence"):
            PipelineOptions(neighbours=3)
        with pytest.raises(ValueError, match="at least 32"):
            PipelineOptions(size="16x16")
        with pytest.raises(ValueError, match="precision"):
            PipelineOptions(precision="fp8")

    def test_missing_image_is_file_not_found(self, scene, checkpoint, tmp_path, no_model_load):
        with pytest.raises(FileNotFoundError, match="nope.png"):
            run_pipeline([scene["paths"][0], tmp_path / "nope.png"], options=_options(scene, checkpoint))


class TestKnownPoses:
    def _write(self, path, T):
        with open(path, "w") as f:
            for M in T:
                f.write("\n".join(" ".join(f"{x:.17g}" for x in row) for row in M.tolist()) + "\n\n")
        return path

    def test_file_and_array_set_poses_and_units(self, scene, checkpoint, model, tmp_path, monkeypatch):
        # the untrained network's flow does not match the images (overlap 4-15%, fmnet.photometric), which would
        # leave every target out of the validity; this test is about the poses' units, not the overlap check
        monkeypatch.setattr("fmnet.pipeline.validity.MIN_OVERLAP", 0.0)
        T = scene["T"]
        opts = _options(scene, checkpoint)
        [from_file] = run_pipeline(scene["paths"], options=opts.replace(poses=self._write(tmp_path / "p.txt", T)),
                                   model=model)
        [from_array] = run_pipeline(scene["paths"], options=opts.replace(poses=T), model=model)
        T2 = T.clone()
        T2[:, :3, 3] *= 2.0
        [doubled] = run_pipeline(scene["paths"], options=opts.replace(poses=T2), model=model)
        assert from_file.poses_from == "file" and from_array.poses_from == "given" and from_file.unit == "metre"
        assert torch.allclose(from_file.T_tgt_src, T, atol=1e-9), "the given poses must come back unchanged"
        assert torch.equal(from_file.depth, from_array.depth)
        ok = from_file.valid & doubled.valid
        ratio = float((doubled.depth[ok] / from_file.depth[ok]).median())
        assert abs(ratio - 2.0) < 1e-3, f"depth must follow the translations' units (ratio {ratio})"


def test_flat_exports_without_importing_opencv():
    assert fmnet.run_pipeline is run_pipeline and fmnet.PipelineOptions is PipelineOptions
    code = ("import sys, fmnet; assert 'cv2' not in sys.modules, 'import fmnet imported OpenCV'; "
            "fmnet.run_pipeline; assert 'cv2' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


class TestDegenerateMotionFlagged:
    """Independent of the network (an untrained one here): the feature-based model selection and the detail check."""

    @pytest.fixture(scope="class")
    def room(self, tmp_path_factory):
        import cv2

        from tests.baselines._scenes import make_sequence

        seq = make_sequence(320, 256)
        folder = tmp_path_factory.mktemp("room")
        R = fmgeo_rotation((0.0, 1.0, 0.15), 4.0)
        turned = cv2.warpPerspective(seq.source, seq.K @ R @ np.linalg.inv(seq.K), (320, 256),
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        thumb = cv2.resize(cv2.resize(seq.source, (8, 8), interpolation=cv2.INTER_AREA), (320, 256),
                           interpolation=cv2.INTER_LINEAR)
        paths = {}
        for name, img in (("source", seq.source), ("moved", seq.targets[0]), ("turned", turned), ("thumb", thumb)):
            paths[name] = folder / f"{name}.png"
            cv2.imwrite(str(paths[name]), img[:, :, ::-1])
        K = seq.K
        return paths, (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def _run(self, room, checkpoint, model, target, source="source"):
        paths, fxfycxcy = room
        # detail is judged at the network size: at 64x32 an 8x8 thumbnail is barely upscaled
        opts = PipelineOptions(intrinsics=fxfycxcy, weights=checkpoint, size=(160, 128), device="cpu")
        (res,) = run_pipeline([paths[source], paths[target]], options=opts, model=model)
        return res

    def test_pure_rotation_is_unobservable(self, room, checkpoint, model, caplog):
        with caplog.at_level(logging.WARNING, logger="fmnet.pipeline"):
            res = self._run(room, checkpoint, model, "turned")
        entry = res.summary["per_target"][0]
        assert entry["translation_observable"] is False and entry["rotation_inlier_ratio"] >= 0.8
        assert "translation unobservable" in caplog.text
        assert not res.valid.any() and float(res.depth.abs().max()) == 0.0, "a pure rotation gave depth"
        assert res.summary["usable_parallax"] is False

    def test_real_translation_is_observable(self, room, checkpoint, model):
        entry = self._run(room, checkpoint, model, "moved").summary["per_target"][0]
        assert entry["translation_observable"] is True and entry["rotation_inlier_ratio"] < 0.5

    def test_upscaled_thumbnail_is_low_detail(self, room, checkpoint, model, caplog):
        with caplog.at_level(logging.WARNING, logger="fmnet.pipeline"):
            res = self._run(room, checkpoint, model, "moved", source="thumb")
        assert res.summary["low_detail"] is True and res.summary["detail_ratio"] < 0.06
        assert "almost no detail" in caplog.text
        assert self._run(room, checkpoint, model, "moved").summary["low_detail"] is False


def fmgeo_rotation(axis, deg):
    import fmgeo

    a = torch.tensor(axis, dtype=torch.float64)
    return fmgeo.axis_angle_to_matrix(a / a.norm() * np.radians(deg)).numpy()
