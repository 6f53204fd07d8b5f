"""``fmd generate`` (fmnet/cli/generate.py): writes GTA-SfM files that the gta loader reads back."""

import h5py
import pytest

from fmnet.cli import main
from fmnet.data import make_dataset


class TestGenerateCli:
    def test_writes_and_is_deterministic(self, tmp_path):
        args = ["generate", "--scenes", "2", "--views", "3", "--size", "64x48", "--seed", "11", "--quiet"]
        assert main(args + ["--out", str(tmp_path / "a")]) == 0
        assert main(args + ["--out", str(tmp_path / "b")]) == 0
        files = sorted((tmp_path / "a").glob("*.hdf5"))
        assert [f.name for f in files] == ["scene_000000.hdf5", "scene_000001.hdf5"]
        with h5py.File(files[0], "r") as fa, h5py.File(tmp_path / "b" / files[0].name, "r") as fb:
            assert fa.attrs["seed"] == 11 and set(fa.keys()) >= {"image_2", "K_2", "pose_2", "depth_2"}
            assert bytes(fa["image_0"][()]) == bytes(fb["image_0"][()]), "same seed must give the same PNG"
        ds = make_dataset("gta", tmp_path / "a", num_views=3, size=(64, 48))
        assert len(ds) == 2 and ds[1]["targets"].shape == (2, 3, 48, 64)

    def test_skip_existing(self, tmp_path):
        base = ["generate", "--out", str(tmp_path), "--views", "2", "--size", "32x32", "--quiet"]
        assert main(base + ["--scenes", "1"]) == 0
        stamp = (tmp_path / "scene_000000.hdf5").stat().st_mtime_ns
        assert main(base + ["--scenes", "2", "--skip-existing"]) == 0
        assert (tmp_path / "scene_000000.hdf5").stat().st_mtime_ns == stamp
        assert (tmp_path / "scene_000001.hdf5").is_file()

    def test_bad(self, tmp_path, capsys):
        with pytest.raises(SystemExit):
            main(["generate", "--out", str(tmp_path), "--size", "320by256"])
        assert "WxH" in capsys.readouterr().err
        assert main(["generate", "--out", str(tmp_path), "--scenes", "0", "--quiet"]) == 2

    @pytest.mark.parametrize("size", ["100000x100000", "9000x64", "5000x5000"])
    def test_absurd_size_refused_up_front(self, tmp_path, capsys, size):
        """Issue 23: refused before any memory is taken or anything is written (was 13 GB, then a torch error)."""
        with pytest.raises(SystemExit):
            main(["generate", "--out", str(tmp_path / "o"), "--size", size, "--quiet"])
        assert "too large" in capsys.readouterr().err and not (tmp_path / "o").exists()
        from fmnet.data.config import GeneratorConfig

        with pytest.raises(ValueError, match="too large"):
            GeneratorConfig(size=tuple(int(v) for v in size.split("x")))

    def test_help_has_examples(self, capsys):
        with pytest.raises(SystemExit):
            main(["generate", "--help"])
        assert "examples:" in capsys.readouterr().out
