"""Tests of fmnet.io.poses: 4x4 text, TUM lines and COLMAP models read back (the latter with pycolmap)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
import torch

from fmnet.io import read_poses_txt, read_tum, write_colmap_model, write_poses_txt, write_tum


def _rot(axis_angle):
    th = np.linalg.norm(axis_angle)
    if th == 0:
        return np.eye(3)
    k = np.asarray(axis_angle) / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def _poses(n=3, seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = _rot(rng.normal(size=3) * 0.3)
        T[i, :3, 3] = rng.normal(size=3)
    return T


class TestWritePosesTxt:
    @pytest.mark.parametrize("n", [1, 3])
    def test_roundtrip(self, tmp_path, n):
        T = _poses(n)
        names = [f"img{i}.png" for i in range(n)]
        p = write_poses_txt(tmp_path / "poses.txt", torch.from_numpy(T), names, "src.png", unit="metre")
        got_names, got = read_poses_txt(p)
        assert got_names == names
        err = np.abs(got - T).max()
        assert err < 1e-8, f"4x4 text round trip off by {err}"
        head = p.read_text().splitlines()[0]
        assert "X_tgt = R X_src + t" in head and "src.png" in head and "metre" in head

    def test_bad(self, tmp_path):
        with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
            write_poses_txt(tmp_path / "p.txt", np.zeros((2, 3, 4)))
        with pytest.raises(ValueError, match="non-finite"):
            write_poses_txt(tmp_path / "p.txt", np.full((1, 4, 4), np.nan))
        with pytest.raises(ValueError, match="2 entries for 3"):
            write_poses_txt(tmp_path / "p.txt", _poses(3), ["a", "b"])


class TestReadPosesTxt:
    def test_plain_matrices_without_names(self, tmp_path):
        T = _poses(2)
        np.savetxt(tmp_path / "p.txt", T.reshape(-1, 4))
        names, got = read_poses_txt(tmp_path / "p.txt")
        assert names == ["target0", "target1"] and np.allclose(got, T)

    @pytest.mark.parametrize("text,match", [
        ("1 0 0\n", "3 numbers"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "multiple of 4"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n1 0 0 1\n", "last row"),
        ("1 0 0 x\n", "not numbers"),
    ])
    def test_malformed(self, tmp_path, text, match):
        (tmp_path / "p.txt").write_text(text)
        with pytest.raises(ValueError, match=match):
            read_poses_txt(tmp_path / "p.txt")

    def test_missing(self, tmp_path):
        with pytest.raises(FileNotFoundError):
            read_poses_txt(tmp_path / "none.txt")


class TestWriteTum:
    def test_roundtrip_is_inverse_of_relative_pose(self, tmp_path):
        T = _poses(3)
        p = write_tum(tmp_path / "t.txt", T, ["1305031102.175304.png", "b.png", "c.png"], "src.png")
        stamps, cam2world = read_tum(p)
        assert cam2world.shape == (4, 4, 4)
        assert np.allclose(cam2world[0], np.eye(4))
        for i in range(3):
            err = np.abs(cam2world[i + 1] @ T[i] - np.eye(4)).max()
            assert err < 1e-7, f"view {i + 1}: cam2world is not inv(T_tgt_src), off by {err}"
        assert np.allclose(stamps, [0, 1305031102.175304, 2, 3]), f"timestamps {stamps}"

    def test_quaternion_order_xyzw(self, tmp_path):
        T = np.eye(4)[None].copy()
        T[0, :3, :3] = _rot([0, 0, np.pi / 2]).T  # target rotated by +90 deg about z in the source frame
        write_tum(tmp_path / "t.txt", T)
        line = (tmp_path / "t.txt").read_text().splitlines()[2].split()
        q = np.array(line[4:], float)
        assert np.allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-7), f"quaternion {q} not x,y,z,w"


class TestReadTum:
    def test_malformed(self, tmp_path):
        (tmp_path / "t.txt").write_text("0 1 2 3 0 0 0\n")
        with pytest.raises(ValueError, match="7 values"):
            read_tum(tmp_path / "t.txt")
        (tmp_path / "z.txt").write_text("0 1 2 3 0 0 0 0\n")
        with pytest.raises(ValueError, match="zero quaternion"):
            read_tum(tmp_path / "z.txt")


class TestWriteColmapModel:
    @pytest.mark.parametrize("binary", [False, True])
    def test_read_back_with_pycolmap(self, tmp_path, binary):
        T = _poses(2)
        K = np.array([[100.0, 0, 31.5], [0, 101.0, 23.5], [0, 0, 1]])
        folder = write_colmap_model(tmp_path / "m", K, (64, 48), T, ["b.png", "c.png"], "a.png", binary=binary)
        rec = pycolmap.Reconstruction(str(folder))
        assert rec.num_images() == 3 and rec.num_cameras() == 1 and rec.num_reg_images() == 3
        cam = rec.cameras[1]
        assert (cam.width, cam.height) == (64, 48) and cam.model.name == "PINHOLE"
        assert np.allclose(cam.params, [100.0, 101.0, 32.0, 24.0]), f"params {cam.params} (half-pixel shift?)"
        by_name = {im.name: im for im in rec.images.values()}
        assert np.allclose(by_name["a.png"].cam_from_world().matrix(), np.eye(4)[:3])
        for i, name in enumerate(["b.png", "c.png"]):
            err = np.abs(by_name[name].cam_from_world().matrix() - T[i, :3]).max()
            assert err < 1e-9, f"{name}: cam_from_world differs from T_tgt_src by {err}"

    @pytest.mark.parametrize("binary", [False, True])
    def test_round_trip_with_intrinsics_reader(self, tmp_path, binary):
        # Converter pair: fmd K -> COLMAP camera (cx + 0.5) -> fmd K (cx - 0.5) is the identity.
        from fmnet.io import intrinsics_from_colmap
        K = np.array([[311.25, 0, 157.3], [0, 309.5, 121.9], [0, 0, 1]])
        folder = write_colmap_model(tmp_path / "m", K, (320, 256), _poses(2), ["b.png", "c.png"], "a.png",
                                    binary=binary)
        K_back, size = intrinsics_from_colmap(folder)
        assert size == (320, 256)
        err = np.abs(K_back - K).max()
        assert err < 1e-9, f"K after the COLMAP round trip differs by {err}:\n{K_back}"

    def test_duplicate_names(self, tmp_path):
        with pytest.raises(ValueError, match="unique"):
            write_colmap_model(tmp_path / "m", np.eye(3), (4, 4), _poses(1), ["a.png"], "a.png")


class TestBoundedReads:
    """Issue 23: pose files are read only up to 256 MiB."""

    @pytest.mark.parametrize("reader", [read_poses_txt, read_tum])
    def test_dev_zero_and_huge_files(self, tmp_path, reader):
        with pytest.raises(ValueError, match="/dev/zero.*more than"):
            reader("/dev/zero")
        big = tmp_path / "poses.txt"
        with open(big, "wb") as fh:
            fh.truncate(2**33)
        with pytest.raises(ValueError, match=r"poses\.txt.*more than"):
            reader(big)

    def test_a_folder_is_refused(self, tmp_path):
        with pytest.raises(ValueError, match="is a folder"):
            read_poses_txt(tmp_path)


def test_control_characters_and_spaces_in_names_do_not_break_the_files(tmp_path):
    """Issue 23: a newline in a file name broke fmd's own poses.txt and COLMAP model; a space, the COLMAP model."""
    from fmnet.io import colmap_relative_poses

    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, 0, 3] = [0.1, -0.2]
    names, source = ["my frame\n1.png", "b\u2028 2.png"], "src\r\n0.png"
    names_back, T_back = read_poses_txt(write_poses_txt(tmp_path / "poses.txt", T, names, source))
    assert names_back == ["my frame_1.png", "b_ 2.png"] and np.allclose(T_back, T)
    stamps, _ = read_tum(write_tum(tmp_path / "tum.txt", T, names, source))
    assert len(stamps) == 3
    K = np.array([[100.0, 0, 64], [0, 100, 32], [0, 0, 1]])
    write_colmap_model(tmp_path / "colmap", K, (128, 64), T, names, source)
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    assert sorted(im.name for im in rec.images.values()) == ["b__2.png", "my_frame_1.png", "src__0.png"]
    assert np.allclose(colmap_relative_poses(tmp_path / "colmap", source, names), T, atol=1e-9)
