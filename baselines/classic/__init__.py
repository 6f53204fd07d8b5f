"""The classic two-view baseline: SIFT matches, OpenCV USAC consensus refitted by the normalised 8-point
algorithm, pycolmap relative-pose refinement and two-view bundle adjustment, and plane-sweep stereo with
semi-global matching."""

from baselines.classic.bundle_adjustment import BundleAdjustmentConfig, BundleAdjustmentResult, refine_two_view
from baselines.classic.eight_point import fundamental_from_matches, sampson_error_sq
from baselines.classic.errors import ClassicFailure
from baselines.classic.essential import (essential_from_fundamental_k, pose_candidates_from_essential,
                                         pose_from_essential)
from baselines.classic.features import SiftConfig, SiftFeatures, match_descriptors, sift_features, sift_matches
from baselines.classic.method import ClassicConfig, ClassicMethod
from baselines.classic.plane_sweep import PlaneSweepConfig, default_depth_range, plane_sweep_cost, plane_sweep_sgm
from baselines.classic.pose import (PoseConfig, TwoViewGeometry, estimate_pose, estimate_two_view, rotation_inlier_ratio,
                                    translation_observability)
from baselines.classic.ransac import RansacConfig, RansacResult, fundamental_ransac
from baselines.classic.sgm import sgm_aggregate
from baselines.classic.triangulation import triangulate_matches

__all__ = [
    "estimate_pose",
    "estimate_two_view", "rotation_inlier_ratio", "translation_observability",
    "plane_sweep_sgm",
    "ClassicMethod",
    "ClassicConfig",
    "ClassicFailure",
    "PoseConfig",
    "TwoViewGeometry",
    "SiftConfig",
    "SiftFeatures",
    "sift_features",
    "sift_matches",
    "match_descriptors",
    "RansacConfig",
    "RansacResult",
    "fundamental_ransac",
    "fundamental_from_matches",
    "sampson_error_sq",
    "essential_from_fundamental_k",
    "pose_candidates_from_essential",
    "pose_from_essential",
    "triangulate_matches",
    "BundleAdjustmentConfig",
    "BundleAdjustmentResult",
    "refine_two_view",
    "PlaneSweepConfig",
    "default_depth_range",
    "plane_sweep_cost",
    "sgm_aggregate",
]
