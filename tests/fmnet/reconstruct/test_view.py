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
