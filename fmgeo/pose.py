"""Rotations and rigid poses: axis-angle, quaternions, 4x4 poses, relative poses and pose errors.

A pose is named by its direction: ``T_tgt_src`` maps source-camera points to the target camera,
``X_t = R X_s + t``; ``T_world_cam`` (cam2world) maps camera points to the world.

Built on kornia's primitives (``kornia.geometry.liegroup.So3`` for exp/log, ``kornia.geometry.conversions`` for
quaternions, ``kornia.geometry.linalg`` for inverse and relative transformations); fmgeo adds the argument checks,
any leading batch dims, broadcasting of relative poses and the ``w >= 0`` quaternion sign.
"""

from __future__ import annotations

import math
from typing import Tuple

import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion
from kornia.geometry.liegroup import So3
from kornia.geometry.linalg import inverse_transformation, relative_transformation

from ._checks import check_tensor
from ._ops import vector_norm

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "pose_from_rt",
    "rt_from_pose",
    "invert_pose",
    "relative_pose",
    "rotation_error_deg",
    "translation_error_deg",
]


def _flat(x: torch.Tensor, tail: int) -> torch.Tensor:
    """``(..., *tail_dims)`` -> ``(N, *tail_dims)`` (kornia's functions take one batch dim)."""
    return x.reshape((-1,) + tuple(x.shape[x.ndim - tail:]))


def axis_angle_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from axis-angle vectors (the SO(3) exponential, kornia's ``So3.exp``).

    ``r = theta * axis``; through the unit quaternion ``(cos(theta/2), sin(theta/2) axis)``, so values and
    gradients are finite and exact at ``r = 0`` and for small ``theta``.

    Args:
        r: ``(..., 3)`` axis-angle vectors (radians).

    Returns:
        ``(..., 3, 3)`` rotation matrices.

    Example:
        >>> axis_angle_to_matrix(torch.tensor([0., 0., math.pi / 2])).round()
        tensor([[ 0., -1.,  0.],
                [ 1.,  0.,  0.],
                [ 0.,  0.,  1.]])
    """
    check_tensor(r, "r", ("...", 3))
    return So3.exp(_flat(r, 1)).matrix().reshape(r.shape[:-1] + (3, 3))


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(w, x, y, z)`` (kornia's order, ``w >= 0``) of rotation matrices
    (kornia's ``rotation_matrix_to_quaternion``, sign fixed to ``w >= 0``).

    TUM RGB-D trajectory files store ``qx qy qz qw`` (xyzw): reorder with ``q[..., [1, 2, 3, 0]]``.

    Args:
        R: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 4)`` quaternions ``(w, x, y, z)`` with ``w >= 0``.
    """
    check_tensor(R, "R", ("...", 3, 3))
    q = rotation_matrix_to_quaternion(_flat(R, 2)).reshape(R.shape[:-2] + (4,))
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from quaternions ``(w, x, y, z)`` (normalised first).

    Args:
        q: ``(..., 4)`` quaternions in ``(w, x, y, z)`` order (kornia's). For TUM's ``xyzw`` pass
            ``q[..., [3, 0, 1, 2]]``.

    Returns:
        ``(..., 3, 3)`` rotation matrices.

    Raises:
        ValueError: if ``q`` has the wrong shape, non-finite values or a zero-norm quaternion.
    """
    check_tensor(q, "q", ("...", 4))
    n = vector_norm(q, -1, keepdim=True)
    if q.numel() and bool((n < 1e-12).any()):
        raise ValueError("q contains a zero-norm quaternion")
    return quaternion_to_rotation_matrix(_flat(q / n, 1)).reshape(q.shape[:-1] + (3, 3))


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors ``theta * axis`` (``theta`` in ``[0, pi]``) of rotation matrices.

    The SO(3) logarithm (kornia's ``So3.from_matrix(R).log()``, through the unit quaternion), so the identity
    gives ``r = 0`` with finite gradients.

    Args:
        R: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 3)`` axis-angle vectors.
    """
    check_tensor(R, "R", ("...", 3, 3))
    return So3.from_matrix(_flat(R, 2)).log().reshape(R.shape[:-2] + (3,))


def pose_from_rt(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """4x4 rigid poses from rotations and translations.

    Args:
        R: ``(..., 3, 3)`` rotations.
        t: ``(..., 3)`` translations.

    Returns:
        ``(..., 4, 4)`` poses ``[[R, t], [0, 1]]``.
    """
    check_tensor(R, "R", ("...", 3, 3))
    check_tensor(t, "t", ("...", 3))
    if R.shape[:-2] != t.shape[:-1]:
        raise ValueError(f"R and t must have the same leading dims, got R {tuple(R.shape)} and t {tuple(t.shape)}")
    top = torch.cat([R, t.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(R.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def rt_from_pose(T: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Rotations and translations of 4x4 rigid poses.

    Args:
        T: ``(..., 4, 4)`` poses.

    Returns:
        ``R (..., 3, 3)`` and ``t (..., 3)``.
    """
    check_tensor(T, "T", ("...", 4, 4))
    return T[..., :3, :3], T[..., :3, 3]


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid poses, ``[[R^T, -R^T t], [0, 1]]`` (e.g. ``T_src_tgt`` from ``T_tgt_src``).

    Args:
        T: ``(..., 4, 4)`` rigid poses.

    Returns:
        ``(..., 4, 4)`` inverse poses.
    """
    check_tensor(T, "T", ("...", 4, 4))
    return inverse_transformation(_flat(T, 2)).reshape(T.shape)


def relative_pose(T_world_src: torch.Tensor, T_world_tgt: torch.Tensor) -> torch.Tensor:
    """Relative pose ``T_tgt_src = inv(T_world_tgt) @ T_world_src`` from two camera-to-world poses.

    Args:
        T_world_src: ``(..., 4, 4)`` camera-to-world pose of the source camera.
        T_world_tgt: ``(..., 4, 4)`` camera-to-world pose of the target camera (same leading dims, or
            broadcastable).

    Returns:
        ``(..., 4, 4)`` ``T_tgt_src`` with ``X_t = R X_s + t``.
    """
    check_tensor(T_world_src, "T_world_src", ("...", 4, 4))
    check_tensor(T_world_tgt, "T_world_tgt", ("...", 4, 4))
    try:
        torch.broadcast_shapes(T_world_src.shape, T_world_tgt.shape)
    except RuntimeError as err:
        raise ValueError(f"T_world_src {tuple(T_world_src.shape)} and T_world_tgt {tuple(T_world_tgt.shape)} "
                         "have mismatched batch dims") from err
    shape = torch.broadcast_shapes(T_world_src.shape, T_world_tgt.shape)
    # kornia's relative_transformation(T_01, T_02) = inv(T_01) @ T_02, here T_01 = T_world_tgt, T_02 = T_world_src
    rel = relative_transformation(_flat(T_world_tgt.expand(shape), 2), _flat(T_world_src.expand(shape), 2))
    return rel.reshape(shape)


def rotation_error_deg(R_pred: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Angle of ``R_pred^T R_gt`` in degrees (DeMoN's rotation error).

    Computed as ``atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2)``, which is accurate for small and large angles.

    Args:
        R_pred: ``(..., 3, 3)`` predicted rotations.
        R_gt: ``(..., 3, 3)`` ground-truth rotations.

    Returns:
        ``(...)`` angles in degrees, in ``[0, 180]``.
    """
    check_tensor(R_pred, "R_pred", ("...", 3, 3))
    check_tensor(R_gt, "R_gt", ("...", 3, 3))
    if R_pred.shape != R_gt.shape:
        raise ValueError(f"R_pred {tuple(R_pred.shape)} and R_gt {tuple(R_gt.shape)} must have the same shape")
    M = R_pred.transpose(-2, -1) @ R_gt
    s = torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    sin = 0.5 * vector_norm(s, -1)
    cos = 0.5 * (M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1.0)
    return torch.rad2deg(torch.atan2(sin, cos))


def translation_error_deg(t_pred: torch.Tensor, t_gt: torch.Tensor) -> torch.Tensor:
    """Angle between translation directions in degrees (scale-free; DeMoN's translation error).

    Args:
        t_pred: ``(..., 3)`` predicted translations.
        t_gt: ``(..., 3)`` ground-truth translations.

    Returns:
        ``(...)`` angles in degrees in ``[0, 180]``; NaN where either vector has zero length (the direction is
        undefined, and a silent 0 would score a degenerate prediction as perfect).
    """
    check_tensor(t_pred, "t_pred", ("...", 3))
    check_tensor(t_gt, "t_gt", ("...", 3))
    if t_pred.shape != t_gt.shape:
        raise ValueError(f"t_pred {tuple(t_pred.shape)} and t_gt {tuple(t_gt.shape)} must have the same shape")
    cross = torch.linalg.cross(t_pred, t_gt, dim=-1).norm(dim=-1)
    dot = (t_pred * t_gt).sum(-1)
    ang = torch.rad2deg(torch.atan2(cross, dot))
    zero = (t_pred.norm(dim=-1) == 0) | (t_gt.norm(dim=-1) == 0)
    return torch.where(zero, torch.full_like(ang, math.nan), ang)
