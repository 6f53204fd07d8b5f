"""The options of the inference pipeline: every option of ``fmd infer`` that is not about printing.

``PipelineOptions`` is frozen; change one with ``options.replace(baseline=0.1)``. Values are checked when the
options are built (a bad value raises the ``ValueError`` that ``fmd infer`` reports, naming the command-line option);
what needs the files (the camera, the images, the poses) is checked by :func:`fmnet.pipeline.run_pipeline` before
the model loads.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from fmnet.io import parse_size
from fmnet.precision import PRECISIONS

__all__ = ["PipelineOptions", "MIN_IMAGE_SIDE", "DEFAULT_NEIGHBOURS", "DEFAULT_PIXELS"]

MIN_IMAGE_SIDE = 32  # smaller images (on disk, or the network size) carry too little for the network's 1/32 level
DEFAULT_NEIGHBOURS = 2  # targets per source in sequence mode
DEFAULT_PIXELS = 320 * 256  # network pixels when the checkpoint records no training size


def _numbers(value: Any, what: str) -> tuple:
    """An array-like of numbers as (nested) tuples of floats, so that the options stay hashable and comparable."""
    a = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value, dtype=np.float64)
    if a.ndim == 0:
        raise ValueError(f"{what} must be a string, a path or an array of numbers, got {value!r}")

    def nested(x):
        return tuple(nested(y) for y in x) if isinstance(x, list) else x

    return nested(a.tolist())


@dataclass(frozen=True)
class PipelineOptions:
    """Options of :func:`fmnet.pipeline.run_pipeline`, one per option of ``fmd infer`` (docs/cli.md).

    Attributes:
        intrinsics: the camera in pixels of the images **as they are on disk**: ``"fx,fy,cx,cy"``, a text file
            (``fx fy cx cy``, a 3x3 ``K``, a 3x4 / 4x4 matrix whose top-left block is ``K``), a COLMAP
            ``cameras.txt`` / ``cameras.bin``; or, from Python, 4 numbers ``(fx, fy, cx, cy)`` or a ``(3, 3)``
            array. ``--intrinsics``.
        colmap: a COLMAP model folder whose camera (of the image named like the source, or the only one) is used
            instead of ``intrinsics``. ``--colmap``.
        weights: an ``FMD.save`` file, a training checkpoint or a ``fmd train`` run folder; ``None`` = the shipped
            weights. Also where the default network size is read from (``config.data.size`` of its record).
            ``--weights``.
        size: the network input size ``(W, H)`` (or ``"WxH"``), both sides at least 32; ``None`` = about the
            training resolution's pixel count, sides multiples of 32, the images' aspect. ``--size``.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"``; ``None`` = CUDA when available. ``--device``.
        precision: ``"fp32"``, ``"bf16"`` or ``"auto"`` (see fmnet/precision.py); ``None`` = the model's
            ``default_precision``. ``--precision``.
        baseline: length of the first target's translation (metres): depth and translations become metric.
            ``--baseline``.
        poses: where the poses come from: ``"auto"`` (the default; None means the same): per target the best
            source that passes its checks, the classic pipeline, else one robust solve over SIFT matches and the
            network's flow, else the network's own pose (:mod:`fmnet.pipeline.auto`; the source of each is in
            the results); ``"network"``: the network's own (the paper's method); ``"classic"``: the SIFT +
            8-point pipeline, per source; a file of 4x4 ``T_tgt_src`` (the ``poses.txt`` format, one source), a
            COLMAP model folder (images found by name); or, from Python, an ``(N, 4, 4)`` array of ``T_tgt_src``
            for the N targets of one source. With every source except a file, a model or an array the network
            estimates flow and depth along the chosen poses' epipolar lines. ``--poses``.
        depth: ``"fused"`` (default): where the poses are not the network's own (every ``poses`` but
            ``"network"``), the classic plane sweep + SGM along them (at the network size) where it is confident,
            the network's depth elsewhere on the sweep's scale (:func:`fmnet.pipeline.auto.sweep_fused_depth`;
            ``summary.json`` says the share of each); ``"network"``: the depth network's output only. ``--depth``.
        source: with a folder, the file name of the source (default: its first image). ``--source``.
        glob: with a folder, only the images whose name matches (``"*.color.png"``). ``--glob``.
        sequence: every image is a source in turn, its ``neighbours`` nearest frames its targets. ``--sequence``.
        neighbours: targets per source with ``sequence`` (``None`` = 2). ``--neighbours``.
        motion_prior: ``None`` or ``"forward"``: where the network's own pose is used (``poses="network"``, or
            ``"auto"`` where no geometric source passes), its coarsest pose level starts from forward motion
            (:meth:`fmnet.FMD.predict`'s ``motion_prior``: for a camera that moves along its optical axis,
            driving). ``--motion-prior``.
        derotate: where the network's own pose is used, this many more passes on the targets turned back by the
            rotation so far (:meth:`fmnet.FMD.predict`'s ``derotate``: for cameras that turn more than they move;
            each pass costs one more network run). 0 (default) = off. ``--derotate``.

    Raises:
        ValueError: a non-positive ``baseline``, ``neighbours`` without ``sequence``, a ``size`` side below 32, an
            unknown ``precision``, both ``intrinsics`` and ``colmap``.
    """

    intrinsics: str | os.PathLike | tuple | None = None
    colmap: str | os.PathLike | None = None
    weights: str | os.PathLike | None = None
    size: tuple[int, int] | None = None
    device: str | None = None
    precision: str | None = "auto"
    baseline: float | None = None
    poses: str | os.PathLike | tuple | None = "auto"
    depth: str = "fused"
    source: str | None = None
    glob: str | None = None
    sequence: bool = False
    neighbours: int | None = None
    motion_prior: str | None = None
    derotate: int = 0

    def __post_init__(self) -> None:
        if self.intrinsics is not None and not isinstance(self.intrinsics, (str, os.PathLike)):
            object.__setattr__(self, "intrinsics", _numbers(self.intrinsics, "intrinsics"))
        if self.poses is not None and not isinstance(self.poses, (str, os.PathLike)):
            object.__setattr__(self, "poses", _numbers(self.poses, "poses"))
        if isinstance(self.size, str):
            object.__setattr__(self, "size", parse_size(self.size))
        elif self.size is not None:
            object.__setattr__(self, "size", (int(self.size[0]), int(self.size[1])))
        if self.intrinsics is not None and self.colmap is not None:
            raise ValueError("give the camera once: --intrinsics or --colmap, not both")
        if self.baseline is not None and not (math.isfinite(self.baseline) and self.baseline > 0):
            raise ValueError(f"--baseline must be a positive length, got {self.baseline}")
        if self.neighbours is not None and not self.sequence:
            raise ValueError("--neighbours only applies with --sequence")
        if self.size is not None and min(self.size) < MIN_IMAGE_SIDE:
            raise ValueError(f"--size {self.size[0]}x{self.size[1]}: both sides must be at least {MIN_IMAGE_SIDE}")
        if self.depth not in ("fused", "network"):
            raise ValueError(f"--depth must be 'fused' or 'network', got {self.depth!r}")
        from fmnet.flow_motion import check_motion_prior

        check_motion_prior(self.motion_prior, "--motion-prior")
        if isinstance(self.derotate, bool) or not isinstance(self.derotate, int) or self.derotate < 0:
            raise ValueError(f"--derotate must be an int >= 0 (the number of derotated passes), got {self.derotate!r}")
        if self.precision is not None and self.precision not in PRECISIONS:
            raise ValueError(f"--precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")

    @property
    def targets_per_source(self) -> int:
        """``neighbours`` with its default (2): the targets of each source in sequence mode."""
        return DEFAULT_NEIGHBOURS if self.neighbours is None else int(self.neighbours)

    @property
    def camera(self) -> str:
        """Where the camera comes from, in words (the ``intrinsics`` or ``colmap`` value)."""
        if self.intrinsics is None:
            return str(self.colmap)
        return str(self.intrinsics) if isinstance(self.intrinsics, (str, os.PathLike)) else "intrinsics"

    def replace(self, **changes: Any) -> PipelineOptions:
        """A copy with ``changes`` applied (checked like a new one)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The options as JSON-friendly values (paths as strings)."""
        return {f.name: (os.fspath(v) if isinstance(v, os.PathLike) else v)
                for f in dataclasses.fields(self) for v in [getattr(self, f.name)]}
