"""fmnet: the Flow-Motion and Depth networks (Wang & Shen, RA-L 2020) with multi-view fusion.

``fmnet.load()`` returns the shipped model; :class:`FMD` ``.predict(source, targets, K)`` gives depth, poses and
flow for images of any size. ``fmnet.run_pipeline(images, out, fmnet.PipelineOptions(...))`` is ``fmd infer`` from
Python (images or a folder in, depth, flow and poses per source out). The geometry (cost volumes, epipolar sampling,
triangulation) lives in ``fmgeo``.
"""

from typing import TYPE_CHECKING

from fmnet._version import __version__

if TYPE_CHECKING:  # the names as type checkers and IDEs see them
    from fmnet.checkpoint import load_into, read_checkpoint, save_checkpoint
    from fmnet.config import PRESETS, DepthConfig, FlowMotionConfig, FMDConfig
    from fmnet.depth import DepthEncoder, DepthNet, depth_inputs_from_flow
    from fmnet.derotation import derotate_images, derotation_homography, flow_through_homography
    from fmnet.flow_motion import FlowMotionNet, calibrated_correspondences
    from fmnet.fusion import FusionDecoder, mean_pool_views
    from fmnet.model import DEFAULT_WEIGHTS, FMD, FMDResult, load
    from fmnet.padding import InputPadder
    from fmnet.pose_head import PoseHead
    from fmnet.pyramid import FeaturePyramid
    from fmnet.tracks import corners_from_image, pose_from_tracks, tracks_from_flow, tracks_from_flows
    from fmnet.pipeline import (PipelineOptions, SourceResult, iter_pipeline, load_model, make_jobs, predict_views,
                                run_pipeline)

# Every public name is imported on first use (PEP 562), so ``import fmnet`` (and ``fmd --version``) does not import
# torch; ``fmnet.FMD`` / ``from fmnet import load`` import the module that defines it.
_LAZY = {
    "load_into": "fmnet.checkpoint", "read_checkpoint": "fmnet.checkpoint", "save_checkpoint": "fmnet.checkpoint",
    "PRESETS": "fmnet.config", "DepthConfig": "fmnet.config", "FlowMotionConfig": "fmnet.config",
    "FMDConfig": "fmnet.config",
    "DepthEncoder": "fmnet.depth", "DepthNet": "fmnet.depth", "depth_inputs_from_flow": "fmnet.depth",
    "derotation_homography": "fmnet.derotation", "derotate_images": "fmnet.derotation",
    "flow_through_homography": "fmnet.derotation",
    "FlowMotionNet": "fmnet.flow_motion", "calibrated_correspondences": "fmnet.flow_motion",
    "FusionDecoder": "fmnet.fusion", "mean_pool_views": "fmnet.fusion",
    "DEFAULT_WEIGHTS": "fmnet.model", "FMD": "fmnet.model", "FMDResult": "fmnet.model", "load": "fmnet.model",
    "InputPadder": "fmnet.padding",
    "PoseHead": "fmnet.pose_head",
    "FeaturePyramid": "fmnet.pyramid",
    "corners_from_image": "fmnet.tracks", "pose_from_tracks": "fmnet.tracks", "tracks_from_flow": "fmnet.tracks",
    "tracks_from_flows": "fmnet.tracks",
    "ReconstructOptions": "fmnet.reconstruct",
}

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
    "derotation_homography",
    "derotate_images",
    "flow_through_homography",
    "corners_from_image",
    "tracks_from_flow",
    "tracks_from_flows",
    "pose_from_tracks",
    "save_checkpoint",
    "read_checkpoint",
    "load_into",
    # the inference pipeline (fmnet.pipeline: it needs OpenCV and pycolmap)
    "run_pipeline",
    "iter_pipeline",
    "PipelineOptions",
    "SourceResult",
    "make_jobs",
    "load_model",
    "predict_views",
]

_PIPELINE = ("run_pipeline", "iter_pipeline", "PipelineOptions", "SourceResult", "make_jobs", "load_model",
             "predict_views")


def __getattr__(name: str):
    if name == "reconstruct":  # the subpackage (fmnet.reconstruct.reconstruct(...)), imported when first used
        import importlib

        return importlib.import_module("fmnet.reconstruct")
    if name in _LAZY or name in _PIPELINE:
        import importlib

        value = getattr(importlib.import_module(_LAZY.get(name, "fmnet.pipeline")), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module 'fmnet' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
