"""Output paths are checked before the work (issue 23): ``fmd eval --json``, ``fmd compare --out`` and
``fmd export --onnx`` naming a folder or an unwritable place fail at once with one line; a failed re-export keeps
the earlier .onnx file."""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path

import pytest

from fmnet.cli import main
from fmnet.output_paths import check_output_dir, check_output_file


@pytest.fixture
def no_work(monkeypatch):
    """The evaluation and the model loading fail loudly: the path checks must come first."""
    import fmnet
    import fmnet.cli._evalcommon as common
    import fmnet.cli.compare as compare
    import fmnet.cli.eval as eval_cli

    def work(*args, **kwargs):
        raise AssertionError("the work started before the output path was checked")

    for mod in (common, compare, eval_cli):
        monkeypatch.setattr(mod, "run_evaluation", work)
    monkeypatch.setattr(fmnet, "load", work)


def _unwritable(tmp_path) -> Path:
    if hasattr(os, "geteuid") and os.geteuid() == 0:  # root ignores permission bits: a kernel folder refuses
        if not Path("/sys").is_dir():
            pytest.skip("running as root without /sys")
        return Path("/sys/fmd-out")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    return ro / "sub"


def _one_error(caplog, *words):
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "\n" not in errors[0], errors
    assert all(w in errors[0] for w in words), errors[0]


class TestChecksComeFirst:
    def test_eval_json_a_folder(self, tmp_path, no_work, caplog):
        with caplog.at_level(logging.ERROR):
            assert main(["eval", "--format", "synthetic", "--limit", "1", "--json", str(tmp_path), "--quiet"]) == 2
        _one_error(caplog, "--json", "is a folder")

    def test_eval_md_under_a_file(self, tmp_path, no_work, caplog):
        (tmp_path / "f").write_text("x")
        with caplog.at_level(logging.ERROR):
            assert main(["eval", "--format", "synthetic", "--md", str(tmp_path / "f" / "t.md"), "--quiet"]) == 2
        _one_error(caplog, "--md", "is a file")

    def test_eval_json_unwritable(self, tmp_path, no_work, caplog):
        where = _unwritable(tmp_path)
        try:
            with caplog.at_level(logging.ERROR):
                assert main(["eval", "--format", "synthetic", "--json", str(where / "r.json"), "--quiet"]) == 2
            _one_error(caplog, "--json")
        finally:
            if where.parent != Path("/sys"):
                where.parent.chmod(0o755)

    def test_compare_out_a_file(self, tmp_path, no_work, caplog):
        (tmp_path / "f").write_text("x")
        with caplog.at_level(logging.ERROR):
            assert main(["compare", "--format", "synthetic", "--methods", "trivial", "--out", str(tmp_path / "f"),
                         "--quiet"]) == 2
        _one_error(caplog, "--out", "not a folder")

    def test_compare_out_with_a_folder_in_place_of_a_result(self, tmp_path, no_work, caplog):
        (tmp_path / "compare.json").mkdir()
        with caplog.at_level(logging.ERROR):
            assert main(["compare", "--format", "synthetic", "--methods", "trivial", "--out", str(tmp_path),
                         "--quiet"]) == 2
        _one_error(caplog, "compare.json", "is a folder")

    def test_export_onnx_a_folder_or_unwritable(self, tmp_path, no_work, caplog):
        with caplog.at_level(logging.ERROR):
            assert main(["export", "--onnx", str(tmp_path), "--size", "64x32", "--quiet"]) == 2
        _one_error(caplog, "--onnx", "is a folder")
        where = _unwritable(tmp_path)
        caplog.clear()
        try:
            with caplog.at_level(logging.ERROR):
                assert main(["export", "--onnx", str(where / "m.onnx"), "--size", "64x32", "--quiet"]) == 2
            _one_error(caplog, "--onnx")
        finally:
            if where.parent != Path("/sys"):
                where.parent.chmod(0o755)


def test_helpers(tmp_path):
    assert check_output_file(tmp_path / "a" / "b.json", "--json") == tmp_path / "a" / "b.json"
    assert (tmp_path / "a").is_dir() and list((tmp_path / "a").iterdir()) == [], "the probe file was left"
    with pytest.raises(ValueError, match="is a folder"):
        check_output_file(str(tmp_path / "new") + "/", "--json")
    assert check_output_dir(tmp_path / "d" / "e", "--out").is_dir()


def test_failed_reexport_keeps_the_good_file(tmp_path, monkeypatch):
    import torch

    import fmnet
    from fmnet.export_onnx import export_onnx
    from tests.fmnet._pair import tiny_config

    path = tmp_path / "m.onnx"
    path.write_bytes(b"a good earlier export")

    def full_disk(model, args, f, **kwargs):
        with open(f, "wb") as fh:
            fh.write(b"truncat")
        raise OSError(errno.ENOSPC, "No space left on device", str(f))

    monkeypatch.setattr(torch.onnx, "export", full_disk)
    with pytest.raises(OSError):
        export_onnx(fmnet.FMD(tiny_config()), path, width=64, height=32)
    assert path.read_bytes() == b"a good earlier export"
    assert [p.name for p in tmp_path.iterdir()] == ["m.onnx"], "the partial file was left"


@pytest.fixture
def no_methods(monkeypatch):
    """Building the methods (loading a model) fails loudly: the options must be checked first."""
    import fmnet.cli._evalcommon as common

    def work(*args, **kwargs):
        raise AssertionError("the methods were built before the options were checked")

    monkeypatch.setattr(common, "build_methods", work)


class TestDatasetOptions:
    """Issue 23: ``--option bogus=1`` was a TypeError traceback from make_dataset's keyword arguments."""

    @pytest.mark.parametrize("command", ["eval", "compare"])
    def test_unknown_option_named_before_the_work(self, tmp_path, no_methods, caplog, command):
        args = [command, "--format", "synthetic", "--option", "bogus=1", "--quiet"]
        args += ["--out", str(tmp_path / "o"), "--methods", "trivial"] if command == "compare" else []
        with caplog.at_level(logging.ERROR):
            assert main(args) == 2
        _one_error(caplog, "--option bogus", "'synthetic' loader has no option 'bogus'", "seed", "length")

    def test_fixed_option_refused(self, no_methods, caplog):
        with caplog.at_level(logging.ERROR):
            assert main(["eval", "--format", "synthetic", "--option", "size=[64, 32]", "--quiet"]) == 2
        _one_error(caplog, "--option size", "--size")

    def test_options_of_a_sequence_loader_include_its_bases(self):
        from fmnet.cli._evalcommon import dataset_options

        opts = dataset_options("7scenes")
        assert "gap" in opts and "K" in opts and "path" not in opts and "num_views" not in opts

    def test_type_error_from_make_dataset_is_a_value_error(self, monkeypatch):
        import fmnet.cli._evalcommon as common
        import fmnet.data

        def strict(format, path=None, num_views=2, size=(320, 256), **kw):
            raise TypeError(f"__init__() got an unexpected keyword argument '{next(iter(kw))}'")

        monkeypatch.setattr(fmnet.data, "make_dataset", strict)
        with pytest.raises(ValueError, match="--option colour: the 'synthetic' loader has no option 'colour'"):
            common._make_dataset("synthetic", None, 2, (64, 32), {"colour": 1})

    def test_export_check_option(self, tmp_path, caplog):
        with caplog.at_level(logging.ERROR):
            assert main(["export", "--onnx", str(tmp_path / "m.onnx"), "--size", "64x32", "--check-data",
                         str(tmp_path), "--check-format", "7scenes", "--check-option", "gapp=2", "--quiet"]) == 2
        _one_error(caplog, "--check-option gapp", "gap")
        assert not (tmp_path / "m.onnx").exists()
