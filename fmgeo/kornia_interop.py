"""Adapters between fmgeo's tensors and kornia's types: ``PinholeCamera`` and ``Se3``.

fmgeo and kornia share the pixel convention (integer pixel centres, ``u`` = column), the quaternion order
``(w, x, y, z)`` and ``x2^T F x1 = 0`` with image 1 = source, so the adapters only repackage:

- ``K (B, 3, 3)`` <-> ``PinholeCamera.intrinsics (B, 4, 4)`` (``K`` in the top-left block).
- ``T_tgt_src (B, 4, 4)`` (``X_t = R X_s + t``) <-> ``Se3`` acting as ``X_t = se3 * X_s``; kornia names it
  ``dst_from_src``.
- A ``PinholeCamera``'s ``extrinsics`` are world-to-camera (``T_cam_world``); two cameras give
  ``T_tgt_src = T_tgt_world @ inv(T_src_world)``.

Example:
    >>> K = torch.tensor([[[100., 0., 49.5], [0., 100., 39.5], [0., 0., 1.]]])
    >>> cam = camera_from_fmgeo(K, torch.eye(4)[None], 80, 100)
    >>> torch.equal(intrinsics_from_camera(cam), K)
    True
"""

from __future__ import annotations

from typing import Tuple

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.liegroup import Se3, So3
from kornia.geometry.quaternion import Quaternion

from ._checks import check_batch, check_intrinsics, check_rotation, check_same_dtype, check_tensor
from .pose import invert_pose, pose_from_rt

__all__ = [
    "camera_from_fmgeo",
    "intrinsics_from_camera",
    "pose_from_camera",
    "relative_pose_from_cameras",
    "se3_from_pose",
    "pose_from_se3",
]


def camera_from_fmgeo(K: torch.Tensor, T_cam_world: torch.Tensor, height: int, width: int) -> PinholeCamera:
    """A kornia ``PinholeCamera`` from fmgeo intrinsics and a world-to-camera pose.

    Args:
        K: ``(B, 3, 3)`` intrinsics in pixels of a ``height x width`` image.
        T_cam_world: ``(B, 4, 4)`` world-to-camera pose (kornia's ``extrinsics``); pass ``invert_pose`` of a
            cam2world pose, or the identity for the source camera of a pair.
        height: image height in pixels.
        width: image width in pixels.

    Returns:
        ``PinholeCamera`` with ``intrinsics (B, 4, 4)``, ``extrinsics (B, 4, 4)``, ``height``/``width`` ``(B,)``.

    Raises:
        ValueError: bad ``K``, a pose that is not rigid, batch or dtype mismatch, or a non-positive size.
    """
    check_intrinsics(K, "K")
    sT = check_tensor(T_cam_world, "T_cam_world", ("B", 4, 4))
    check_rotation(T_cam_world[..., :3, :3], "T_cam_world[..., :3, :3]", ("B", 3, 3))
    B = check_batch({"K": K.shape[0], "T_cam_world": sT["B"]})
    check_same_dtype({"K": K, "T_cam_world": T_cam_world})
    for name, v in (("height", height), ("width", width)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    intr = torch.eye(4, dtype=K.dtype, device=K.device).repeat(B, 1, 1)
    intr[:, :3, :3] = K.expand(B, 3, 3)
    size = torch.ones(B, dtype=K.dtype, device=K.device)
    return PinholeCamera(intr, T_cam_world.expand(B, 4, 4).clone(), size * height, size * width)


def intrinsics_from_camera(camera: PinholeCamera) -> torch.Tensor:
    """``K (B, 3, 3)`` of a kornia ``PinholeCamera`` (same pixel convention, no change of values)."""
    if not isinstance(camera, PinholeCamera):
        raise ValueError(f"camera must be a kornia PinholeCamera, got {type(camera).__name__}")
    K = camera.intrinsics[..., :3, :3].clone()
    check_intrinsics(K, "camera.intrinsics")
    return K


def pose_from_camera(camera: PinholeCamera) -> torch.Tensor:
    """World-to-camera pose ``T_cam_world (B, 4, 4)`` (kornia's ``extrinsics``) of a ``PinholeCamera``."""
    if not isinstance(camera, PinholeCamera):
        raise ValueError(f"camera must be a kornia PinholeCamera, got {type(camera).__name__}")
    T = camera.extrinsics.clone()
    check_tensor(T, "camera.extrinsics", ("B", 4, 4))
    return T


def relative_pose_from_cameras(src: PinholeCamera, tgt: PinholeCamera) -> torch.Tensor:
    """``T_tgt_src (B, 4, 4)`` (``X_t = R X_s + t``) of two kornia cameras: ``T_tgt_world @ inv(T_src_world)``."""
    T_src_world, T_tgt_world = pose_from_camera(src), pose_from_camera(tgt)
    check_batch({"src": T_src_world.shape[0], "tgt": T_tgt_world.shape[0]})
    return T_tgt_world @ invert_pose(T_src_world)


def se3_from_pose(T: torch.Tensor) -> Se3:
    """A kornia ``Se3`` from rigid 4x4 poses (``T_tgt_src`` becomes kornia's ``dst_from_src``).

    Args:
        T: ``(B, 4, 4)`` rigid poses.

    Returns:
        ``Se3`` with ``se3 * X_s = R X_s + t``.
    """
    check_tensor(T, "T", ("B", 4, 4))
    check_rotation(T[..., :3, :3], "T[..., :3, :3]", ("B", 3, 3))
    return Se3(So3(Quaternion.from_matrix(T[..., :3, :3])), T[..., :3, 3])


def pose_from_se3(se3: Se3) -> torch.Tensor:
    """``(B, 4, 4)`` pose of a kornia ``Se3`` (``X_t = se3 * X_s``)."""
    if not isinstance(se3, Se3):
        raise ValueError(f"se3 must be a kornia Se3, got {type(se3).__name__}")
    R, t = rt_from_se3(se3)
    return pose_from_rt(R, t)


def rt_from_se3(se3: Se3) -> Tuple[torch.Tensor, torch.Tensor]:
    """``R (B, 3, 3)``, ``t (B, 3)`` of a kornia ``Se3`` (batched; an unbatched ``Se3`` gives ``B = 1``)."""
    R = se3.so3.matrix()
    t = se3.t if isinstance(se3.t, torch.Tensor) else se3.t.data
    if R.ndim == 2:
        R, t = R[None], t.reshape(1, 3)
    return R, t
