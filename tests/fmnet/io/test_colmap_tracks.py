"""The COLMAP model fmd writes holds only tracks its cameras explain (issue 23): a small mean reprojection error by
pycolmap's own measure, even where the flow disagrees with the pose and depth."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
import torch

from fmnet.data import make_dataset
from fmnet.io import consistent_observations, write_prediction


@pytest.fixture(scope="module")
def pair():
    return make_dataset("synthetic", num_views=3, size=(128, 96), seed=3, length=1)[0]


def _write(pair, folder, flows):
    return write_prediction(folder, pair["source"], pair["K"], pair["depth"][0], flows, pair["T_tgt_src"],
                            colmap_points=4000, atomic=False)


def test_tracks_the_cameras_do_not_explain_are_left_out(pair, tmp_path):
    flows = pair["flow"].clone()
    flows[0, :, :, ::2] += 6.0  # every other column of the first target: flow 8.5 px off the geometry
    flows[1, :, ::3] -= torch.tensor([4.0, -3.0]).view(2, 1, 1)
    _write(pair, tmp_path, flows)
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    assert rec.num_points3D() > 500
    error = rec.compute_mean_reprojection_error()
    assert error < 1.0, f"mean reprojection error {error:.2f} px"
    lengths = [p.track.length() for p in rec.points3D.values()]
    assert min(lengths) >= 2, "a point seen by one view only"
    cam = rec.cameras[1]
    for image in rec.images.values():  # every observation within 2 px of its point's projection
        pose = image.cam_from_world()
        for p2d in image.points2D:
            X = pose * rec.points3D[p2d.point3D_id].xyz
            assert np.linalg.norm(cam.img_from_cam(X) - p2d.xy) <= 2.0 + 1e-6


def test_consistent_observations_keeps_exact_and_drops_far(pair):
    K = pair["K"].double().numpy()
    T = pair["T_tgt_src"][:1].double().numpy()
    pts = np.array([[0.1, 0.2, 3.0], [-0.3, 0.1, 5.0], [0.0, 0.0, -2.0]])
    proj = (pts @ T[0, :3, :3].T + T[0, :3, 3]) @ K.T
    exact = proj[:, :2] / proj[:, 2:]
    src = (pts @ K.T)[:, :2] / (pts @ K.T)[:, 2:]
    obs = consistent_observations(pts, [src, exact + [[0.5, 0.0], [3.0, 0.0], [0.0, 0.0]]], K, T, max_error=2.0)
    assert np.isfinite(obs[1][0]).all() and np.isnan(obs[1][1]).all(), "1 px kept, 3 px dropped"
    assert np.isnan(obs[0][2]).all() and np.isnan(obs[1][2]).all(), "a point behind the camera is not seen"
    with pytest.raises(ValueError, match="observations must be 2 arrays"):
        consistent_observations(pts, [src], K, T)
