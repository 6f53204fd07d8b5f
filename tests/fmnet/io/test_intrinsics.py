"""Tests of fmnet.io.intrinsics: every accepted form, COLMAP cameras through pycolmap, malformed input."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from fmnet.io import intrinsics_from_colmap, intrinsics_from_text, intrinsics_from_values, read_intrinsics

K_EXPECT = np.array([[525.0, 0.0, 319.5], [0.0, 520.0, 239.5], [0.0, 0.0, 1.0]])


def _colmap_model(folder, model="PINHOLE", params=(525.0, 520.0, 320.0, 240.0), binary=False, images=True,
                  second_camera=True):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=640, height=480, params=list(params),
                                                    camera_id=1))
    if second_camera:
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=640, height=480,
                                                        params=[100.0, 100.0, 320.0, 240.0], camera_id=2))
    if images and second_camera:
        rec.add_image_with_trivial_frame(pycolmap.Image(name="a.png", camera_id=1, image_id=1),
                                         pycolmap.Rigid3d())
        rec.add_image_with_trivial_frame(pycolmap.Image(name="b.png", camera_id=2, image_id=2),
                                         pycolmap.Rigid3d())
    folder.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(folder))
    return folder


class TestIntrinsicsFromValues:
    def test_matrix(self):
        assert np.array_equal(intrinsics_from_values(525, 520, 319.5, 239.5), K_EXPECT)

    @pytest.mark.parametrize("vals", [(0, 1, 2, 3), (-5, 5, 1, 1), (float("nan"), 1, 1, 1)])
    def test_bad(self, vals):
        with pytest.raises(ValueError, match="focal|non-finite"):
            intrinsics_from_values(*vals)


class TestIntrinsicsFromText:
    @pytest.mark.parametrize("text", [
        "525 520 319.5 239.5",
        "# my camera\n525, 520, 319.5, 239.5  # fx fy cx cy\n",
        "525 0 319.5\n0 520 239.5\n0 0 1\n",
        "[[525, 0, 319.5], [0, 520, 239.5], [0, 0, 1]]",
        "525 0 319.5 0\n0 520 239.5 0\n0 0 1 0\n0 0 0 1\n",  # ScanNet 4x4
        "5.25e+02 0 3.195e2 0\n0 520 239.5 0\n0 0 1 0\n",  # 3x4
    ])
    def test_forms(self, text):
        K = intrinsics_from_text(text)
        assert np.allclose(K, K_EXPECT), f"parsed {K.tolist()}"

    @pytest.mark.parametrize("text,match", [
        ("525 520 319.5", "3 numbers"),
        ("fx=525 520 319 239", "not a number"),
        ("", "0 numbers"),
        ("525 0 319.5\n0 520 239.5\n1 0 1\n", "last row"),
        ("-525 0 319.5\n0 520 239.5\n0 0 1\n", "focal"),
    ])
    def test_malformed(self, text, match):
        with pytest.raises(ValueError, match=match):
            intrinsics_from_text(text, where="file 'K.txt'")


class TestIntrinsicsFromColmap:
    @pytest.mark.parametrize("binary", [False, True])
    def test_model_folder_by_image_name(self, tmp_path, binary):
        folder = _colmap_model(tmp_path / "sparse" / "0", binary=binary)
        K, size = intrinsics_from_colmap(tmp_path, image_name="a.png")
        assert size == (640, 480)
        assert np.allclose(K, K_EXPECT), f"COLMAP half-pixel shift not applied: {K.tolist()}"
        K2, _ = intrinsics_from_colmap(folder, image_name="images/b.png")
        assert np.isclose(K2[0, 0], 100.0)

    @pytest.mark.parametrize("binary", [False, True])
    def test_lone_cameras_file(self, tmp_path, binary):
        _colmap_model(tmp_path / "m", binary=binary, images=False)
        lone = tmp_path / "lone"
        lone.mkdir()
        ext = "bin" if binary else "txt"
        (lone / f"cameras.{ext}").write_bytes((tmp_path / "m" / f"cameras.{ext}").read_bytes())
        K, size = intrinsics_from_colmap(lone / f"cameras.{ext}", camera_id=1)
        assert np.allclose(K, K_EXPECT) and size == (640, 480)

    def test_distortion_warned(self, tmp_path, caplog):
        _colmap_model(tmp_path, model="SIMPLE_RADIAL", params=(525.0, 320.0, 240.0, 0.1))
        K, _ = intrinsics_from_colmap(tmp_path, camera_id=1)
        assert np.isclose(K[0, 0], 525.0) and np.isclose(K[1, 1], 525.0)
        assert "distortion" in caplog.text

    def test_ambiguous_camera(self, tmp_path):
        _colmap_model(tmp_path)
        with pytest.raises(ValueError, match="2 cameras"):
            intrinsics_from_colmap(tmp_path, image_name="unknown.png")
        with pytest.raises(ValueError, match="no camera 7"):
            intrinsics_from_colmap(tmp_path, camera_id=7)

    def test_missing(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="no cameras"):
            intrinsics_from_colmap(tmp_path)

    def test_malformed_cameras_txt(self, tmp_path):
        (tmp_path / "cameras.txt").write_text("1 PINHOLE 640 480 525\n")
        with pytest.raises(ValueError, match="could not be read"):
            intrinsics_from_colmap(tmp_path / "cameras.txt")


class TestReadIntrinsics:
    @pytest.mark.parametrize("spec", ["525,520,319.5,239.5", "525 520 319.5 239.5", " 525, 520,319.5 ,239.5"])
    def test_values(self, spec):
        K, size = read_intrinsics(spec)
        assert np.allclose(K, K_EXPECT) and size is None

    def test_text_file(self, tmp_path):
        (tmp_path / "K.txt").write_text("525 0 319.5\n0 520 239.5\n0 0 1\n")
        K, size = read_intrinsics(tmp_path / "K.txt")
        assert np.allclose(K, K_EXPECT) and size is None

    def test_colmap_paths(self, tmp_path):
        _colmap_model(tmp_path / "one", images=False, second_camera=False)
        K, size = read_intrinsics(tmp_path / "one" / "cameras.txt")
        assert np.allclose(K, K_EXPECT) and size == (640, 480)
        renamed = tmp_path / "camera_model.txt"
        renamed.write_text((tmp_path / "one" / "cameras.txt").read_text())
        K2, _ = read_intrinsics(renamed)
        assert np.allclose(K2, K_EXPECT)
        _colmap_model(tmp_path / "two")
        K3, _ = read_intrinsics(tmp_path / "two", image_name="b.png")
        assert np.isclose(K3[0, 0], 100.0)

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="neither"):
            read_intrinsics(tmp_path / "K.txt")
        with pytest.raises(FileNotFoundError, match="neither"):
            read_intrinsics("525,520,319.5")

    def test_malformed_file(self, tmp_path):
        (tmp_path / "K.txt").write_text("fx: 525\n")
        with pytest.raises(ValueError, match="K.txt"):
            read_intrinsics(tmp_path / "K.txt")
        (tmp_path / "K.bin").write_bytes(b"\x00\xff" * 10)
        with pytest.raises(ValueError, match="K.bin"):
            read_intrinsics(tmp_path / "K.bin")


class TestBoundedReads:
    """Issue 23: an intrinsics file is read only up to 4 MiB (``/dev/zero`` read until out of memory before)."""

    def test_dev_zero(self):
        with pytest.raises(ValueError, match="/dev/zero.*more than 4,194,304 bytes"):
            read_intrinsics("/dev/zero")

    def test_huge_file(self, tmp_path):
        big = tmp_path / "K.txt"
        with open(big, "wb") as fh:
            fh.write(b"525 525 320 240\n")
            fh.truncate(2**33)  # sparse: 8 GiB declared
        with pytest.raises(ValueError, match="K.txt.*more than"):
            read_intrinsics(big)

    def test_binary_garbage(self, tmp_path):
        bad = tmp_path / "K.dat"
        bad.write_bytes(b"\xff\xfe\x00\x81" * 10)
        with pytest.raises(ValueError, match="not a text file"):
            read_intrinsics(bad)


def test_colmap_image_with_a_missing_camera(tmp_path):
    """Issue 23: pycolmap's 'IndexError: Rig with ID 7' becomes a ValueError naming the model and the problem."""
    from fmnet.io import read_colmap_model

    (tmp_path / "cameras.txt").write_text("1 PINHOLE 128 64 100 100 64 32\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 7 frame00.png\n\n2 1 0 0 0 0.1 0 0 1 frame01.png\n\n")
    (tmp_path / "points3D.txt").write_text("")
    for read in (lambda: intrinsics_from_colmap(tmp_path, image_name="frame00.png"),
                 lambda: read_intrinsics(tmp_path), lambda: read_colmap_model(tmp_path)):
        with pytest.raises(ValueError, match=r"could not be read: Rig with ID 7.*camera \(or rig\)"):
            read()
