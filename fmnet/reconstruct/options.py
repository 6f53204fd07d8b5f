"""The options of ``fmd reconstruct`` (:class:`ReconstructOptions`) and the choice of the pair poses.

``DEFAULT_POSES = "auto"``: the pipeline's default pose estimate. While the pipeline does not accept ``"auto"``
yet (checked at run time by :func:`pipeline_poses`), the classic SIFT + 8-point poses are used instead, with a
log line saying so.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fmnet.reconstruct.fuse import FusionConfig
from fmnet.reconstruct.keyframes import KeyframeConfig
from fmnet.reconstruct.sweep import SweepConfig

#: ``ReconstructOptions.keyframe_files``: :data:`fmnet.io.outputs.WRITE_FILES` (kept here so that the options do not
#: import the writers)
KEYFRAME_FILES = ("all", "depth")

__all__ = ["ReconstructOptions", "DEFAULT_POSES", "POSE_CHOICES", "FUSE_DEPTH_CHOICES", "pipeline_poses", "pair_depth"]

log = logging.getLogger("fmnet.reconstruct")

DEFAULT_POSES = "auto"  # the one place that says which pair poses a reconstruction uses by default
POSE_CHOICES = ("auto", "classic", "network")
FUSE_DEPTH_CHOICES = ("sweep", "network")
_FALLBACK = "classic"


def _pipeline_accepts(mode: str) -> bool:
    """Whether :func:`fmnet.pipeline.pose_source` understands ``mode`` (rather than reading it as a file name)."""
    from fmnet.pipeline import pose_source

    probe = Path("__fmd_reconstruct_probe__")
    try:
        pose_source(mode, [(probe / "a.png", [probe / "b.png"])], None, sequence=False)
    except Exception:  # noqa: BLE001 - any refusal means the mode is not there (a missing file "auto", ...)
        return False
    return True


def pipeline_poses(requested: str) -> tuple[str | None, str]:
    """The ``PipelineOptions.poses`` value for a requested pose source.

    Args:
        requested: ``"auto"`` (the pipeline's default pose estimate, or ``"classic"`` where the pipeline has none
            yet), ``"classic"`` or ``"network"`` (the network's own poses).

    Returns:
        ``(value for PipelineOptions.poses, the name of what is used)``.

    Raises:
        ValueError: an unknown choice.
    """
    if requested not in POSE_CHOICES:
        raise ValueError(f"--poses must be one of {', '.join(POSE_CHOICES)}, got {requested!r}")
    if requested == "network":  # the pipeline's "network" where it has one, else its default (the network's)
        return ("network" if _pipeline_accepts("network") else None), "network"
    if requested == "auto":
        if _pipeline_accepts("auto"):
            return "auto", "auto"
        log.info("the pipeline has no --poses auto yet: using the %s poses", _FALLBACK)
        return _FALLBACK, _FALLBACK
    return requested, requested


def pair_depth(fuse_depth: str) -> str:
    """The ``PipelineOptions.depth`` of the keyframe pairs for a ``fuse_depth`` choice.

    With ``"sweep"`` every keyframe is swept again over its neighbours with the refined poses
    (:mod:`fmnet.reconstruct.sweep`), so the pair's own two-view sweep (``"fused"``) would be computed and thrown
    away: the pairs give the network's depth only (``"network"``), which the chain's scale, the depth scales and
    the sweep's depth range use. With ``"network"`` the pair's depth is the one fused, so it keeps the pipeline's
    default (``"fused"``: its plane sweep where confident).

    Raises:
        ValueError: an unknown choice.
    """
    if fuse_depth not in FUSE_DEPTH_CHOICES:
        raise ValueError(f"--fuse-depth must be one of {', '.join(FUSE_DEPTH_CHOICES)}, got {fuse_depth!r}")
    return "network" if fuse_depth == "sweep" else "fused"


@dataclass(frozen=True)
class ReconstructOptions:
    """Options of :func:`fmnet.reconstruct.reconstruct`, one per option of ``fmd reconstruct`` (docs/reconstruct.md).

    Attributes:
        intrinsics: the camera in pixels of the frames on disk (as :attr:`fmnet.PipelineOptions.intrinsics`).
            ``--intrinsics``.
        colmap: a COLMAP model folder whose camera is used instead. ``--colmap``.
        glob: only the frames whose file name matches (``"*.color.jpg"``). ``--glob``.
        weights, size, device, precision: the network, as in ``fmd infer``.
        poses: the pair poses: ``"auto"`` (default, :data:`DEFAULT_POSES`), ``"classic"`` or ``"network"``.
            ``--poses``.
        baseline: the distance between the first two keyframes in metres: the trajectory, depth and cloud
            become metric. ``--baseline``.
        known_poses: a TUM file of camera-to-world poses of (some of) the frames, with the timestamps
            :func:`fmnet.reconstruct.frame_timestamp` gives them: the result is aligned onto them (Sim(3)) and so
            takes their frame and units. ``--known-poses``.
        keyframes: the keyframe selection's thresholds (``--min-parallax``, ``--max-gap``).
        window: each keyframe's SIFT features are matched with up to this many previous keyframes (the newest
            first, while they still overlap) for the bundle adjustment's tracks. ``--window``.
        refine: run the bundle adjustment (``--no-refine`` keeps the chained poses).
        refine_intrinsics: the bundle adjustment also refines the focal lengths and the principal point (one camera
            for all frames), for a camera whose intrinsics are not known well; the plane sweep, the fusion,
            ``summary.json``'s ``K`` and the COLMAP model then use the refined ones (``K_given`` keeps the given;
            the keyframes' own folders, written before, use the given). Off by default: measured on the shared
            sequences it helps where the given camera is off and costs where it is not (docs/reconstruct.md,
            "KITTI's drift is the sample's camera"); refined intrinsics that move by more than 20% are refused
            (``summary.json``'s ``refinement.intrinsics_rejected``). ``--refine-intrinsics``.
        fusion: the depth-consistency filter of ``fused.ply`` (``--fuse-neighbours``, ``--fuse-tol``,
            ``--fuse-views``).
        fuse_depth: the depth that is fused: ``"sweep"`` (default: a plane sweep over the neighbouring keyframes
            with the refined poses, :mod:`fmnet.reconstruct.sweep`) or ``"network"`` (the pairs' network depth,
            scaled to the adjusted points). ``--fuse-depth``.
        sweep: the plane sweep's options (``--sweep-neighbours``, ``--sweep-planes``, ``--sweep-size``).
        keyframe_files: what each keyframe's folder holds: ``"all"`` (default: what ``fmd infer`` writes, with
            pictures, flow, a point cloud and a COLMAP model of the pair: about 11 MB a 640x480 keyframe) or
            ``"depth"`` (its depth, poses, intrinsics and ``summary.json``, beside the sweep's depth: 0.21x the
            bytes on 7-Scenes; the trajectory, the model and ``fused.ply`` are the same). ``--keyframe-files``.
        max_frames: use only the first frames (``--max-frames``).
        motion_prior: ``None`` or ``"forward"`` (a forward-moving camera: driving): the pairs' network passes start
            their coarsest pose solve from forward motion (:attr:`fmnet.PipelineOptions.motion_prior`).
            ``--motion-prior``.
        derotate: where a pair's pose is the network's own (``poses="network"``, or ``"auto"`` where the classic
            and joint solves are refused), this many more network passes on the target turned back by the rotation
            so far (:attr:`fmnet.PipelineOptions.derotate`, :meth:`fmnet.FMD.predict`'s ``derotate``: for cameras
            that turn more than they move; each pass costs one more network run). 0 (default) = off.
            ``--derotate``.
    """

    intrinsics: str | os.PathLike | tuple | None = None
    colmap: str | os.PathLike | None = None
    glob: str | None = None
    weights: str | os.PathLike | None = None
    size: tuple[int, int] | None = None
    device: str | None = None
    precision: str | None = "auto"
    poses: str = DEFAULT_POSES
    baseline: float | None = None
    known_poses: str | os.PathLike | None = None
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    window: int = 6
    refine: bool = True
    refine_intrinsics: bool = False
    fusion: FusionConfig = field(default_factory=FusionConfig)
    fuse_depth: str = "sweep"
    sweep: SweepConfig = field(default_factory=SweepConfig)
    keyframe_files: str = "all"
    max_frames: int | None = None
    motion_prior: str | None = None
    derotate: int = 0

    def __post_init__(self) -> None:
        if self.intrinsics is not None and not isinstance(self.intrinsics, (str, os.PathLike)):
            a = np.asarray(self.intrinsics, dtype=np.float64)
            if a.shape not in ((4,), (3, 3)):
                raise ValueError(f"intrinsics must be 'fx,fy,cx,cy', a file, 4 numbers or a 3x3 matrix, got shape "
                                 f"{a.shape}")
            object.__setattr__(self, "intrinsics", tuple(map(tuple, a)) if a.ndim == 2 else tuple(a.tolist()))
        if isinstance(self.size, str):
            from fmnet.io import parse_size

            object.__setattr__(self, "size", parse_size(self.size))
        if self.poses not in POSE_CHOICES:
            raise ValueError(f"--poses must be one of {', '.join(POSE_CHOICES)}, got {self.poses!r}")
        if self.baseline is not None and not (math.isfinite(self.baseline) and self.baseline > 0):
            raise ValueError(f"--baseline must be a positive length, got {self.baseline}")
        if self.baseline is not None and self.known_poses is not None:
            raise ValueError("give the scale once: --baseline or --known-poses, not both")
        if self.fuse_depth not in FUSE_DEPTH_CHOICES:
            raise ValueError(f"--fuse-depth must be one of {', '.join(FUSE_DEPTH_CHOICES)}, got {self.fuse_depth!r}")
        if self.window < 1:
            raise ValueError(f"--window must be at least 1, got {self.window}")
        if self.refine_intrinsics and not self.refine:
            raise ValueError("--refine-intrinsics needs the bundle adjustment (it is what refines them): drop "
                             "--no-refine")
        if self.keyframe_files not in KEYFRAME_FILES:
            raise ValueError(f"--keyframe-files must be one of {', '.join(KEYFRAME_FILES)}, got "
                             f"{self.keyframe_files!r}")
        if self.max_frames is not None and self.max_frames < 2:
            raise ValueError(f"--max-frames must be at least 2, got {self.max_frames}")
        if self.intrinsics is not None and self.colmap is not None:
            raise ValueError("give the camera once: --intrinsics or --colmap, not both")
        from fmnet.flow_motion import check_motion_prior

        check_motion_prior(self.motion_prior, "--motion-prior")
        if isinstance(self.derotate, bool) or not isinstance(self.derotate, int) or self.derotate < 0:
            raise ValueError(f"--derotate must be an int >= 0 (the number of derotated passes), got {self.derotate!r}")

    def replace(self, **changes: Any) -> ReconstructOptions:
        """A copy with ``changes`` applied (checked like a new one)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The options as JSON-friendly values."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if dataclasses.is_dataclass(v):
                v = dataclasses.asdict(v)
            elif isinstance(v, os.PathLike):
                v = os.fspath(v)
            out[f.name] = v
        return out
