"""A COLMAP model with several cameras: the images of a run must share the source's intrinsics, or be refused."""

from __future__ import annotations

import logging

import pytest

from fmnet.pipeline.camera import camera_from_spec


@pytest.fixture()
def model(tmp_path):
    """Cameras 1 and 3 share intrinsics, camera 2 has another focal length; a.png, b.png, c.png, d.png."""
    (tmp_path / "cameras.txt").write_text("# Camera list\n1 PINHOLE 64 48 50 50 32 24\n"
                                          "2 PINHOLE 64 48 60 60 32 24\n3 PINHOLE 64 48 50 50 32 24\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0.1 0 0 1 b.png\n\n"
                                         "3 1 0 0 0 0.2 0 0 2 c.png\n\n4 1 0 0 0 0.3 0 0 3 d.png\n\n")
    (tmp_path / "points3D.txt").write_text("")
    return tmp_path


def test_target_of_another_camera_is_refused(model):
    with pytest.raises(ValueError, match=r"c\.png uses camera 2 \(fx=60.*source a\.png uses other intrinsics"):
        camera_from_spec(colmap=model, image_name="a.png", image_names=["a.png", "b.png", "c.png"])
    with pytest.raises(ValueError, match=r"c\.png uses camera 2"):  # the same model given as --intrinsics
        camera_from_spec(intrinsics=str(model / "cameras.txt"), image_name="a.png", image_names=["a.png", "c.png"])


def test_images_sharing_the_source_intrinsics_pass(model):
    K, size = camera_from_spec(colmap=model, image_name="a.png", image_names=["a.png", "b.png", "d.png"])
    assert float(K[0, 0]) == 50.0 and size == (64, 48)
    K2, _ = camera_from_spec(colmap=model, image_name="c.png", image_names=["c.png"])
    assert float(K2[0, 0]) == 60.0, "each source gets its own camera"


def test_several_cameras_without_the_run_images_warn(model, caplog):
    with caplog.at_level(logging.WARNING, logger="fmnet.pipeline"):
        camera_from_spec(colmap=model, image_name="a.png")
    assert "its images use 3 cameras" in caplog.text
