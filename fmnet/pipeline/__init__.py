"""fmnet.pipeline: depth, flow and poses for your own images, from Python; ``fmd infer`` is a thin wrapper of it.

.. code-block:: python

    import fmnet

    options = fmnet.PipelineOptions(intrinsics="525,525,319.5,239.5", baseline=0.1)
    for r in fmnet.run_pipeline("frames/", out="out/", options=options):
        print(r.name, r.depth.shape, r.median_depth, r.valid_fraction)

Modules, one concept each:

- :mod:`~fmnet.pipeline.options`: :class:`PipelineOptions`, every option of ``fmd infer``;
- :mod:`~fmnet.pipeline.jobs`: which images are sources and targets (:func:`make_jobs`), reading them;
- :mod:`~fmnet.pipeline.camera`: the intrinsics and their plausibility;
- :mod:`~fmnet.pipeline.poses`: known poses (a file, a COLMAP model, an array, the classic pipeline);
- :mod:`~fmnet.pipeline.auto`: the default poses (``--poses auto``): per target the best source that passes its
  checks (classic, a joint SIFT + flow solve, the network), and the ``fmd-auto`` evaluation method;
- :mod:`~fmnet.pipeline.resources`: device, memory estimate, output folder;
- :mod:`~fmnet.pipeline.weights`: loading a checkpoint and its training size;
- :mod:`~fmnet.pipeline.predict`: one source through the network on one scale (:func:`predict_views`);
- :mod:`~fmnet.pipeline.validity`: where the depth is determined;
- :mod:`~fmnet.pipeline.runner`: :func:`run_pipeline` and :class:`SourceResult`;
- :mod:`~fmnet.pipeline.demo`: the scenario of ``fmd demo`` (:func:`run_demo`).
"""

from fmnet.pipeline.auto import AutoConfig, AutoMethod, TargetPose, auto_job, auto_poses
from fmnet.pipeline.camera import camera_from_spec, check_camera, check_camera_plausible
from fmnet.pipeline.demo import DemoResult, errors_against_truth, run_demo
from fmnet.pipeline.jobs import FrameCache, folder_names, make_jobs
from fmnet.pipeline.options import DEFAULT_NEIGHBOURS, DEFAULT_PIXELS, MIN_IMAGE_SIDE, PipelineOptions
from fmnet.pipeline.poses import KnownPoses, pose_source
from fmnet.pipeline.predict import predict_views, translation_scales
from fmnet.pipeline.resources import (check_memory, check_output_folder, estimate_memory, memory_available,
                                      resolve_device)
from fmnet.pipeline.runner import SourceResult, iter_pipeline, run_pipeline
from fmnet.pipeline.validity import IDENTICAL_MEAN_ABS, MIN_VALID_FRACTION, source_validity
from fmnet.pipeline.weights import load_model, network_size_for

__all__ = [
    # running
    "run_pipeline",
    "iter_pipeline",
    "PipelineOptions",
    "SourceResult",
    # jobs and images
    "make_jobs",
    "folder_names",
    "FrameCache",
    # camera
    "camera_from_spec",
    "check_camera",
    "check_camera_plausible",
    # poses and scale
    "AutoConfig",
    "AutoMethod",
    "TargetPose",
    "auto_job",
    "auto_poses",
    "KnownPoses",
    "pose_source",
    "predict_views",
    "translation_scales",
    # validity
    "source_validity",
    "MIN_VALID_FRACTION",
    "IDENTICAL_MEAN_ABS",
    # resources and model
    "resolve_device",
    "estimate_memory",
    "memory_available",
    "check_memory",
    "check_output_folder",
    "load_model",
    "network_size_for",
    # the demo
    "run_demo",
    "DemoResult",
    "errors_against_truth",
    # constants
    "MIN_IMAGE_SIDE",
    "DEFAULT_NEIGHBOURS",
    "DEFAULT_PIXELS",
]
