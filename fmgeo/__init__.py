"""fmgeo: batched, differentiable two-view geometry for the Flow-Motion and Depth networks.

Conventions (see docs/conventions.md): pixel centres at integer coordinates, ``T_tgt_src`` with
``X_t = R X_s + t``, flow source -> target, ``[x_t, 1]^T F [x_s, 1] = 0``, depth = source z-depth in units of
``t`` with 0 = invalid.
"""

from ._version import __version__
from ._checks import check_intrinsics
from .camera import normalize_pixels, pixel_grid, project_points, scale_intrinsics, unproject_depth
from .cost_volume import (cost_volume_from_grid, default_chunk, epipolar_cost_volume, normalize_features,
                          window_cost_volume, window_grid)
from .epipolar import epipolar_directions, epipolar_grid, regularize_flow
from .essential import (essential_from_correspondences, motion_from_essential, pose_from_correspondences,
                        pose_from_flow, refine_pose_sampson, sampson_distance)
from .fundamental import epipolar_lines, fundamental_from_pose
from .losses import (berhu, depth_gradient_loss, edge_aware_smoothness_loss, flow_loss, motion_loss,
                     photometric_error, photometric_loss, resample_depth, resample_flow, scale_invariant_depth_loss,
                     ssim, warp_by_flow)
from .metrics import depth_metrics, flow_epe
from .pose import (axis_angle_to_matrix, invert_pose, matrix_to_axis_angle, matrix_to_quaternion, pose_from_rt,
                   quaternion_to_matrix, relative_pose, rotation_error_deg, rt_from_pose, translation_error_deg)
from .rotation_only import rotation_from_correspondences, rotation_transfer_error
from .degeneracy import (DEGENERACY_MAX_RATIO, TwoViewDegeneracy, degeneracy_from_flow, homography_from_correspondences,
                         homography_transfer_error, two_view_degeneracy)
from .pose_uncertainty import PoseUncertainty, pose_covariance, pose_uncertainty_from_flow
from .triangulation import rigid_flow, triangulate_depth, triangulation_layer
from .kornia_interop import (camera_from_fmgeo, intrinsics_from_camera, pose_from_camera, pose_from_se3,
                             relative_pose_from_cameras, se3_from_pose)
from ._amp import autocast_geometry as _autocast_geometry

# Mixed precision: under torch.autocast every geometry function of the public API runs in float32 (float64 when
# given float64) with autocast off (see fmgeo/_amp.py). The functions of fundamental, epipolar, cost_volume,
# triangulation, losses and metrics carry the decorator themselves; these camera and pose functions get it here.
normalize_pixels = _autocast_geometry(normalize_pixels)
scale_intrinsics = _autocast_geometry(scale_intrinsics)
project_points = _autocast_geometry(project_points)
unproject_depth = _autocast_geometry(unproject_depth)
axis_angle_to_matrix = _autocast_geometry(axis_angle_to_matrix)
matrix_to_axis_angle = _autocast_geometry(matrix_to_axis_angle)
quaternion_to_matrix = _autocast_geometry(quaternion_to_matrix)
matrix_to_quaternion = _autocast_geometry(matrix_to_quaternion)
pose_from_rt = _autocast_geometry(pose_from_rt)
rt_from_pose = _autocast_geometry(rt_from_pose)
invert_pose = _autocast_geometry(invert_pose)
relative_pose = _autocast_geometry(relative_pose)
rotation_error_deg = _autocast_geometry(rotation_error_deg)
translation_error_deg = _autocast_geometry(translation_error_deg)

__all__ = [
    "camera_from_fmgeo",
    "intrinsics_from_camera",
    "pose_from_camera",
    "relative_pose_from_cameras",
    "se3_from_pose",
    "pose_from_se3",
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
    # relative pose from correspondences
    "essential_from_correspondences",
    "motion_from_essential",
    "pose_from_correspondences",
    "pose_from_flow",
    "refine_pose_sampson",
    "sampson_distance",
    "rotation_from_correspondences",
    "rotation_transfer_error",
    # degenerate two-view geometry (essential vs homography vs rotation)
    "TwoViewDegeneracy",
    "PoseUncertainty",
    "pose_covariance",
    "pose_uncertainty_from_flow",
    "two_view_degeneracy",
    "degeneracy_from_flow",
    "homography_from_correspondences",
    "homography_transfer_error",
    "DEGENERACY_MAX_RATIO",
    # cost volumes
    "epipolar_cost_volume",
    "window_cost_volume",
    "window_grid",
    "cost_volume_from_grid",
    "default_chunk",
    "normalize_features",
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
    "ssim",
    "warp_by_flow",
    "photometric_error",
    "photometric_loss",
    "edge_aware_smoothness_loss",
]
