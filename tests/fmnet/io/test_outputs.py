"""Output folders that cannot destroy a user's data (issue 23): only a complete fmd result is replaced, names are
safe and unique, leftovers of killed runs are recovered, SIGTERM cleans up like Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from fmnet.io import atomic_folder, is_result_folder, recover_interrupted, safe_stem, target_tag
from fmnet.pipeline import folder_names

DEAD_PID = 2**31 - 7  # above any pid_max: never a live process


def _result(folder: Path, tag: str = "old") -> Path:
    folder.mkdir(parents=True)
    (folder / "depth.npy").write_text(tag)
    record = {"format": "fmd-infer", "version": 1, "complete": True, "source": "a.png", "files": ["depth.npy"]}
    (folder / "summary.json").write_text(json.dumps(record))
    return folder


class TestReplacementRule:
    @pytest.mark.parametrize("marker", ["depth.npy", "poses.txt"])
    def test_a_folder_with_only_a_marker_file_is_refused(self, tmp_path, marker):
        dest = tmp_path / "x"
        dest.mkdir()
        (dest / marker).write_text("mine")
        (dest / "notes_important.txt").write_text("precious")
        with pytest.raises(ValueError, match="not an fmd result"):
            with atomic_folder(dest) as tmp:
                (tmp / "depth.npy").write_text("new")
        assert (dest / "notes_important.txt").read_text() == "precious"
        assert [p.name for p in tmp_path.iterdir()] == ["x"]

    @pytest.mark.parametrize("content", ["{not json", "[]", '{"format": "other", "version": 1, "complete": true, '
                                         '"source": "a", "files": []}', '{"format": "fmd-infer"}'])
    def test_an_invalid_summary_is_refused(self, tmp_path, content):
        dest = tmp_path / "x"
        dest.mkdir()
        (dest / "summary.json").write_text(content)
        assert not is_result_folder(dest)
        with pytest.raises(ValueError, match="not an fmd result"):
            with atomic_folder(dest):
                pass
        assert (dest / "summary.json").read_text() == content

    def test_a_valid_result_is_replaced(self, tmp_path):
        dest = _result(tmp_path / "x")
        assert is_result_folder(dest)
        with atomic_folder(dest) as tmp:
            (tmp / "depth.npy").write_text("new")
        assert (dest / "depth.npy").read_text() == "new"
        assert [p.name for p in tmp_path.iterdir()] == ["x"]

    def test_a_symlink_is_not_followed(self, tmp_path):
        target = _result(tmp_path / "elsewhere")
        (tmp_path / "out").mkdir()
        (tmp_path / "out" / "x").symlink_to(target)
        with pytest.raises(ValueError, match="symbolic link"):
            with atomic_folder(tmp_path / "out" / "x"):
                pass
        assert (target / "depth.npy").read_text() == "old"

    @pytest.mark.parametrize("name", ["..", ".hidden"])
    def test_dot_names_refused(self, tmp_path, name):
        (tmp_path / "sub").mkdir()
        with pytest.raises(ValueError, match="not a usable result folder name"):
            with atomic_folder(tmp_path / "sub" / name):
                pass


class TestNames:
    def test_unsafe_stems(self):
        assert safe_stem("..jpg") == "image" and safe_stem("...jpg", "source") == "source"
        assert safe_stem(".hidden.png") == "hidden"
        assert safe_stem("a\nb\tc.png") == "a_b_c"
        assert len(safe_stem("x" * 400 + ".png")) == 100
        assert target_tag(1, "..jpg") == "1_target" and "\n" not in target_tag(2, "a\nb.png")

    def test_folder_names_safe_and_unique(self):
        jobs = [(Path("/d") / n, []) for n in ("x.png", "x.jpg", "x_2.png", "..jpg", "...jpg", ".h.png", "X.png")]
        names = folder_names(jobs)
        assert names == ["x", "x_3", "x_2", "source", "source_2", "h", "X_4"]
        assert all(n and not n.startswith(".") and "/" not in n for n in names)

    def test_folder_names_stay_inside_out(self, tmp_path):
        (tmp_path / "out").mkdir()
        (tmp_path / "out" / "a").symlink_to(tmp_path)
        with pytest.raises(ValueError, match="outside --out"):
            folder_names([(Path("a.png"), [])], out=tmp_path / "out")
        assert folder_names([(Path("b.png"), [])], out=tmp_path / "out") == ["b"]


class TestRecovery:
    def test_old_result_restored_when_no_dest(self, tmp_path):
        _result(tmp_path / f".x.old-{DEAD_PID}-abcd1234", "earlier")
        (tmp_path / f".x.partial-{DEAD_PID}-ffff0000").mkdir()
        assert recover_interrupted(tmp_path) == [tmp_path / "x"]
        assert (tmp_path / "x" / "depth.npy").read_text() == "earlier"
        assert [p.name for p in tmp_path.iterdir()] == ["x"]

    def test_old_removed_when_dest_is_newer(self, tmp_path):
        _result(tmp_path / "x", "newer")
        _result(tmp_path / f".x.old-{DEAD_PID}-abcd1234", "earlier")
        assert recover_interrupted(tmp_path) == []
        assert (tmp_path / "x" / "depth.npy").read_text() == "newer"
        assert [p.name for p in tmp_path.iterdir()] == ["x"]

    def test_a_live_runs_folders_are_left_alone(self, tmp_path):
        partial = tmp_path / f".x.partial-{os.getppid()}-abcd1234"
        partial.mkdir()
        assert recover_interrupted(tmp_path) == [] and partial.is_dir()


def test_sigterm_inside_the_block_cleans_up(tmp_path):
    dest = _result(tmp_path / "x", "earlier")
    code = ("import os, signal, sys, time\n"
            "from fmnet.io import atomic_folder\n"
            "with atomic_folder(sys.argv[1]) as tmp:\n"
            "    (tmp / 'depth.npy').write_text('half')\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    time.sleep(30)\n")
    proc = subprocess.run([sys.executable, "-c", code, str(dest)], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and proc.returncode != -signal.SIGTERM, "SIGTERM killed it without cleanup"
    assert "Terminated" in proc.stderr, proc.stderr
    assert (dest / "depth.npy").read_text() == "earlier"
    assert [p.name for p in tmp_path.iterdir()] == ["x"], "a half-written folder was left behind"


def test_check_output_folder_restores_every_interrupted_result(tmp_path):
    from fmnet.pipeline.resources import check_output_folder

    _result(tmp_path / f".a.old-{DEAD_PID}-abcd1234", "a")
    _result(tmp_path / f".b.old-{DEAD_PID}-abcd1234", "b")
    (tmp_path / f".c.partial-{DEAD_PID}-abcd1234").mkdir()
    check_output_folder(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]
    assert (tmp_path / "b" / "depth.npy").read_text() == "b"


def test_folder_names_with_out_refuse_a_users_folder_before_the_work(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "poses.txt").write_text("mine")
    (tmp_path / "b").write_text("a file")
    _result(tmp_path / "c")
    (tmp_path / "d").mkdir()
    with pytest.raises(ValueError, match="not an fmd result"):
        folder_names([(Path("a.png"), [])], out=tmp_path)
    with pytest.raises(ValueError, match="is not a folder"):
        folder_names([(Path("b.png"), [])], out=tmp_path)
    assert folder_names([(Path("c.png"), []), (Path("d.png"), []), (Path("e.png"), [])], out=tmp_path) == \
        ["c", "d", "e"]


def test_interleaved_runs_leave_one_complete_result(tmp_path):
    """Two runs writing the same folder at once (interleaved here): the last to finish wins, nothing is left over."""
    dest = _result(tmp_path / "x", "first")

    def fill(tmp, tag):
        record = {"format": "fmd-infer", "version": 1, "complete": True, "source": tag, "files": ["depth.npy"]}
        (tmp / "depth.npy").write_text(tag)
        (tmp / "summary.json").write_text(json.dumps(record))

    with atomic_folder(dest) as a:
        fill(a, "run a")
        with atomic_folder(dest) as b:
            fill(b, "run b")
        assert (dest / "depth.npy").read_text() == "run b"
    assert (dest / "depth.npy").read_text() == "run a" and is_result_folder(dest)
    assert [p.name for p in tmp_path.iterdir()] == ["x"]
