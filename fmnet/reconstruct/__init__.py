"""fmnet.reconstruct: whole sequences: a trajectory, a COLMAP model, per-keyframe depth and a fused point cloud.

.. code-block:: python

    from fmnet.reconstruct import ReconstructOptions, reconstruct

    r = reconstruct("frames/", out="out/", options=ReconstructOptions(intrinsics="525,525,319.5,239.5"))
    print(len(r.names), r.mean_reprojection_error, r.points.shape)

``fmd reconstruct`` is a thin wrapper of :func:`reconstruct`; ``fmd eval-trajectory`` of
:func:`evaluate_trajectory`; ``fmd view`` of :func:`fmnet.reconstruct.view.scene_from_result` and
:func:`fmnet.reconstruct.view.export_glb`. Modules, one concept each:

- :mod:`~fmnet.reconstruct.keyframes`: keyframe selection by parallax (:class:`KeyframeSelector`);
- :mod:`~fmnet.reconstruct.chain`: pair poses chained with one scale (:func:`scale_from_overlap`);
- :mod:`~fmnet.reconstruct.refine`: SIFT tracks and the pycolmap bundle adjustment (:func:`bundle_adjust`);
- :mod:`~fmnet.reconstruct.sweep`: keyframe depth by a plane sweep over its neighbours (:func:`depth_from_sweep`,
  :func:`sweep_keyframes`);
- :mod:`~fmnet.reconstruct.fuse`: the multi-view depth-consistency filter (:func:`fuse_depth_maps`);
- :mod:`~fmnet.reconstruct.trajectory_eval`: ATE after Sim(3) alignment, RPE (:func:`evaluate_trajectory`);
- :mod:`~fmnet.reconstruct.options`: :class:`ReconstructOptions`, the pose choice (:data:`DEFAULT_POSES`);
- :mod:`~fmnet.reconstruct.outputs`: the files of ``OUT``, each written atomically;
- :mod:`~fmnet.reconstruct.run`: :func:`reconstruct` and :class:`ReconstructResult`;
- :mod:`~fmnet.reconstruct.view`: the 3D look (viser) and the ``.glb`` export (trimesh).
"""

# The modules import OpenCV, pycolmap and fmnet.io (the ``cli`` extra) only when they run, so that ``fmd --help``
# lists ``fmd reconstruct`` without them; fmnet.io names the missing extra then.
from fmnet.reconstruct.chain import ChainedTrajectory, scale_from_overlap, scale_from_points, two_view_depths
from fmnet.reconstruct.fuse import FusionConfig, fuse_depth_maps
from fmnet.reconstruct.keyframes import KeyframeConfig, KeyframeDecision, KeyframeSelector, median_displacement
from fmnet.reconstruct.options import (DEFAULT_POSES, FUSE_DEPTH_CHOICES, POSE_CHOICES, ReconstructOptions,
                                       pair_depth, pipeline_poses)
from fmnet.reconstruct.outputs import write_trajectory
from fmnet.reconstruct.refine import (BundleAdjustmentResult, TrackBuilder, bundle_adjust, points_from_depth,
                                      triangulate_track)
from fmnet.reconstruct.run import ReconstructResult, list_frames, reconstruct
from fmnet.reconstruct.sweep import SweepConfig, depth_from_sweep, sweep_keyframes
from fmnet.reconstruct.trajectory_eval import (TrajectoryErrors, associate_timestamps, evaluate_trajectory,
                                               frame_timestamp, read_ground_truth, read_trajectory,
                                               trajectory_errors, umeyama_alignment)

__all__ = [
    # running
    "reconstruct",
    "ReconstructOptions",
    "ReconstructResult",
    "list_frames",
    "DEFAULT_POSES",
    "POSE_CHOICES",
    "FUSE_DEPTH_CHOICES",
    "pipeline_poses",
    "pair_depth",
    # stages
    "KeyframeConfig",
    "KeyframeDecision",
    "KeyframeSelector",
    "median_displacement",
    "ChainedTrajectory",
    "scale_from_overlap",
    "scale_from_points",
    "two_view_depths",
    "TrackBuilder",
    "triangulate_track",
    "points_from_depth",
    "bundle_adjust",
    "BundleAdjustmentResult",
    "SweepConfig",
    "depth_from_sweep",
    "sweep_keyframes",
    "FusionConfig",
    "fuse_depth_maps",
    # trajectories
    "write_trajectory",
    "read_trajectory",
    "read_ground_truth",
    "frame_timestamp",
    "associate_timestamps",
    "umeyama_alignment",
    "trajectory_errors",
    "TrajectoryErrors",
    "evaluate_trajectory",
]
