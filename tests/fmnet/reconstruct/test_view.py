"""The 3D look: a reconstruction folder as a .glb (trimesh reads it back) and in viser's web viewer."""

import json
import urllib.request

import numpy as np
import pytest

from fmnet.io import write_ply
from fmnet.reconstruct import write_trajectory
from fmnet.reconstruct.outputs import SUMMARY_KIND
from fmnet.reconstruct.view import export_glb, frustum_lines, load_scene, serve


@pytest.fixture()
def folder(tmp_path):
    c2w = np.tile(np.eye(4), (3, 1, 1))
    c2w[:, 0, 3] = [0.0, 0.5, 1.0]
    names = ["a.png", "b.png", "c.png"]
    write_trajectory(tmp_path / "trajectory.txt", [0, 1, 2], c2w, names)
    K = [[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]]
    (tmp_path / "summary.json").write_text(json.dumps({"kind": SUMMARY_KIND, "K": K, "image_size": [160, 120],
                                                       "keyframes": [{"name": n} for n in names]}))
    rng = np.random.default_rng(0)
    write_ply(tmp_path / "fused.ply", rng.uniform(-1, 1, (500, 3)) + [0.5, 0, 4],
              rng.integers(0, 255, (500, 3)).astype(np.uint8))
    return tmp_path


def test_glb_export_reads_back(folder, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    scene = load_scene(folder)
    assert scene.cloud == "fused.ply" and len(scene.points) == 500
    path = export_glb(scene, tmp_path / "scene.glb")
    back = trimesh.load(path)
    geoms = back.geometry
    assert set(geoms) == {"cloud", "cameras", "trajectory"}
    assert len(geoms["cloud"].vertices) == 500
    np.testing.assert_allclose(np.sort(geoms["cloud"].vertices, 0), np.sort(scene.points, 0), atol=1e-5)
    assert len(geoms["trajectory"].vertices) == 4  # two segments between three cameras


def test_frustum_lines_start_at_the_camera_centres():
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[1, :3, 3] = [1.0, 2.0, 3.0]
    segs = frustum_lines(c2w, np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]), (101, 101), 2.0)
    assert segs.shape == (16, 2, 3)
    np.testing.assert_allclose(segs[8, 0], [1.0, 2.0, 3.0])
    assert segs[0, 1, 2] == pytest.approx(2.0)  # the image rectangle at depth = scale


def test_load_scene_refuses_other_folders(tmp_path):
    with pytest.raises(FileNotFoundError, match="trajectory.txt"):
        load_scene(tmp_path)


def test_web_viewer_serves_its_page_offline(folder):
    pytest.importorskip("viser")
    server = serve(load_scene(folder), port=8731)  # viser takes the next free port if it is busy
    try:
        html = urllib.request.urlopen(f"http://127.0.0.1:{server.get_port()}/", timeout=30).read()
    finally:
        server.stop()
    assert b"<html" in html[:4000].lower() and len(html) > 10_000  # the bundled client, not a redirect


def _chromium() -> str | None:
    """A headless Chromium (Debian's chromium-headless-shell or chromium; FMD_CHROMIUM names another)."""
    import os
    import shutil

    names = [os.environ.get("FMD_CHROMIUM", ""), "chromium-headless-shell", "chromium", "chromium-browser",
             "google-chrome"]
    return next((shutil.which(n) for n in names if n and shutil.which(n)), None)


def _screenshot(scene, tmp_path, name: str) -> np.ndarray:
    """The viewer of ``scene`` in headless Chromium (software WebGL), as an (H, W, 3) uint8 picture."""
    import socket
    import subprocess

    from PIL import Image

    with socket.socket() as s:  # a free port (viser moves on to the next one if it is taken meanwhile)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = serve(scene, port=port, point_size=0.04)  # a few pixels a point at 4 m
    png = tmp_path / f"{name}.png"
    try:
        cmd = [_chromium(), "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               f"--user-data-dir={tmp_path / ('profile_' + name)}", "--window-size=800,600",
               "--virtual-time-budget=8000", f"--screenshot={png}", f"http://127.0.0.1:{server.get_port()}/"]
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=90)
    finally:
        server.stop()
    assert png.is_file(), f"chromium wrote no screenshot (exit {run.returncode}): {run.stderr[-2000:]}"
    return np.asarray(Image.open(png).convert("RGB"))


def _magenta(picture: np.ndarray) -> int:
    """Pixels of a magenta hue (pale ones too: the viewer may still be fading the scene in)."""
    r, g, b = (picture[..., k].astype(int) for k in range(3))
    return int(((r - g > 60) & (b - g > 60) & (np.abs(r - b) < 60)).sum())


@pytest.mark.slow  # a headless Chromium start and page load (about 9 s): make test-slow, run by CI
def test_web_viewer_shows_the_cloud_in_headless_chromium(folder, tmp_path):
    """The viewer page, rendered by a real browser, shows the cloud: its magenta points are counted in the picture;
    the same scene without the cloud sent shows none (so the count can fail)."""
    pytest.importorskip("viser")
    pytest.importorskip("PIL")
    if _chromium() is None:
        pytest.skip("no headless Chromium found (chromium-headless-shell / chromium on PATH, or FMD_CHROMIUM): "
                    "`make setup` installs Debian's chromium-headless-shell when run as root")
    scene = load_scene(folder)
    scene.colors[:] = (255, 0, 255)
    with_cloud = _screenshot(scene, tmp_path, "cloud")
    scene.points, scene.colors = scene.points[:0], scene.colors[:0]
    without = _screenshot(scene, tmp_path, "none")
    assert _magenta(with_cloud) > 300, f"{_magenta(with_cloud)} magenta pixels: the cloud is not drawn"
    assert _magenta(without) < 20
    # the cameras (red frustums) are drawn in both
    r, g, b = (without[..., k].astype(int) for k in range(3))
    assert ((r - g > 60) & (r - b > 60)).sum() > 50
