"""fmgeo <-> kornia adapters: PinholeCamera and Se3 carry the same K, T_tgt_src and pixel convention."""

from __future__ import annotations

import pytest
import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.liegroup import Se3

import fmgeo
from fmgeo.kornia_interop import (camera_from_fmgeo, intrinsics_from_camera, pose_from_camera, pose_from_se3,
                                  relative_pose_from_cameras, se3_from_pose)

DT = torch.float64
K = torch.tensor([[[256.0, 0.0, 159.5], [0.0, 256.0, 127.5], [0.0, 0.0, 1.0]]], dtype=DT)


def _cam2world(r, t):
    return fmgeo.pose_from_rt(fmgeo.axis_angle_to_matrix(torch.tensor([r], dtype=DT)), torch.tensor([t], dtype=DT))


def test_camera_round_trip():
    T_cam_world = fmgeo.invert_pose(_cam2world([0.1, -0.2, 0.05], [0.5, 0.0, 0.2]))
    cam = camera_from_fmgeo(K, T_cam_world, 256, 320)
    assert isinstance(cam, PinholeCamera) and float(cam.height[0]) == 256 and float(cam.width[0]) == 320
    assert torch.equal(intrinsics_from_camera(cam), K)
    assert torch.equal(pose_from_camera(cam), T_cam_world)


def test_relative_pose_and_projection_agree_with_fmgeo():
    """kornia's camera projection of a source point lands where fmgeo's rigid flow says (conventions doc)."""
    T_world_src, T_world_tgt = torch.eye(4, dtype=DT)[None], _cam2world([0.0, -0.0872665, 0.0], [0.5, 0.0, 0.2])
    src = camera_from_fmgeo(K, fmgeo.invert_pose(T_world_src), 256, 320)
    tgt = camera_from_fmgeo(K, fmgeo.invert_pose(T_world_tgt), 256, 320)
    T = relative_pose_from_cameras(src, tgt)
    torch.testing.assert_close(T, fmgeo.relative_pose(T_world_src, T_world_tgt))
    depth = torch.full((1, 1, 256, 320), 4.0, dtype=DT)
    R, t = fmgeo.rt_from_pose(T)
    flow = fmgeo.rigid_flow(depth, K, R, t)
    X_world = fmgeo.unproject_depth(depth, K)[:, :, 100, 200]  # source frame = world here
    uv = tgt.project(X_world)  # kornia: world point -> target pixel
    torch.testing.assert_close(uv[0], torch.tensor([200.0, 100.0], dtype=DT) + flow[0, :, 100, 200])
    torch.testing.assert_close(uv[0], torch.tensor([190.9406, 98.3529], dtype=DT), atol=1e-4, rtol=0)


def test_se3_round_trip_and_action():
    T = fmgeo.relative_pose(torch.eye(4, dtype=DT)[None], _cam2world([0.3, -0.2, 0.1], [0.5, 0.1, 0.2]))
    se3 = se3_from_pose(T)
    assert isinstance(se3, Se3)
    torch.testing.assert_close(pose_from_se3(se3), T)
    X = torch.tensor([[1.0, -2.0, 4.0]], dtype=DT)
    R, t = fmgeo.rt_from_pose(T)
    torch.testing.assert_close(se3 * X, X @ R[0].T + t)  # kornia's dst_from_src = fmgeo's T_tgt_src


def test_bad_inputs():
    with pytest.raises(ValueError, match="K"):
        camera_from_fmgeo(torch.zeros(1, 3, 3, dtype=DT), torch.eye(4, dtype=DT)[None], 10, 10)
    with pytest.raises(ValueError, match="T_cam_world"):
        camera_from_fmgeo(K, 2 * torch.eye(4, dtype=DT)[None], 10, 10)
    with pytest.raises(ValueError, match="height"):
        camera_from_fmgeo(K, torch.eye(4, dtype=DT)[None], 0, 10)
    with pytest.raises(ValueError, match="camera"):
        intrinsics_from_camera(K)
    with pytest.raises(ValueError, match="se3"):
        pose_from_se3(torch.eye(4))
