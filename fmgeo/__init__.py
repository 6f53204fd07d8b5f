"""fmgeo: batched, differentiable two-view geometry for the Flow-Motion and Depth networks.

Conventions (see docs/conventions.md): pixel centres at integer coordinates, ``T_tgt_src`` with
``X_t = R X_s + t``, flow source -> target, ``[x_t, 1]^T F [x_s, 1] = 0``, depth = source z-depth in units of
``t`` with 0 = invalid.
"""

from ._checks import check_intrinsics
from .camera import normalize_pixels, pixel_grid, project_points, scale_intrinsics, unproject_depth
from .cost_volume import cost_volume_from_grid, default_chunk, epipolar_cost_volume, window_cost_volume, window_grid
from .epipolar import epipolar_directions, epipolar_grid, regularize_flow
from .fundamental import epipolar_lines, fundamental_from_pose
from .losses import (berhu, depth_gradient_loss, flow_loss, motion_loss, resample_depth, resample_flow,
                     scale_invariant_depth_loss)
from .metrics import depth_metrics, flow_epe
from .pose import (axis_angle_to_matrix, invert_pose, matrix_to_axis_angle, matrix_to_quaternion, pose_from_rt,
                   quaternion_to_matrix, relative_pose, rotation_error_deg, rt_from_pose, translation_error_deg)
from .triangulation import rigid_flow, triangulate_depth, triangulation_layer

__all__ = [
    # camera
    "pixel_grid",
    "normalize_pixels",
    "scale_intrinsics",
    "check_intrinsics",
    "project_points",
    "unproject_depth",
    # pose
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
    # epipolar geometry
    "fundamental_from_pose",
    "epipolar_lines",
    "regularize_flow",
    "epipolar_directions",
    "epipolar_grid",
    # cost volumes
    "epipolar_cost_volume",
    "window_cost_volume",
    "window_grid",
    "cost_volume_from_grid",
    "default_chunk",
    # triangulation
    "triangulation_layer",
    "triangulate_depth",
    "rigid_flow",
    # metrics
    "depth_metrics",
    "flow_epe",
    # losses
    "flow_loss",
    "motion_loss",
    "scale_invariant_depth_loss",
    "depth_gradient_loss",
    "berhu",
    "resample_flow",
    "resample_depth",
]
