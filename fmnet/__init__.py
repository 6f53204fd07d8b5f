"""fmnet: the Flow-Motion and Depth networks (Wang & Shen, RA-L 2020) with multi-view fusion.

``fmnet.load()`` returns the shipped model; :class:`FMD` ``.predict(source, targets, K)`` gives depth, poses and
flow for images of any size. The geometry (cost volumes, epipolar sampling, triangulation) lives in ``fmgeo``.
"""

from fmnet.checkpoint import load_into, read_checkpoint, save_checkpoint
from fmnet.config import PRESETS, DepthConfig, FlowMotionConfig, FMDConfig
from fmnet.depth import DepthEncoder, DepthNet, depth_inputs_from_flow
from fmnet.flow_motion import FlowMotionNet, calibrated_correspondences
from fmnet.fusion import FusionDecoder, mean_pool_views
from fmnet.model import DEFAULT_WEIGHTS, FMD, FMDResult, load
from fmnet.padding import InputPadder
from fmnet.pose_head import PoseHead
from fmnet.pyramid import FeaturePyramid

__all__ = [
    "FMD",
    "FMDResult",
    "FMDConfig",
    "FlowMotionConfig",
    "DepthConfig",
    "PRESETS",
    "load",
    "DEFAULT_WEIGHTS",
    "FlowMotionNet",
    "DepthNet",
    "DepthEncoder",
    "FusionDecoder",
    "FeaturePyramid",
    "PoseHead",
    "InputPadder",
    "mean_pool_views",
    "depth_inputs_from_flow",
    "calibrated_correspondences",
    "save_checkpoint",
    "read_checkpoint",
    "load_into",
]
