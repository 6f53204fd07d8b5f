"""Known poses: the ones that replace the network's, from a file, a COLMAP model, an array or the classic pipeline.

Poses are ``T_tgt_src (N, 4, 4)`` float64 (``X_tgt = R X_src + t``, docs/conventions.md). Known translations carry
their units: depth comes out in the units of the first target's known translation.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fmnet.io import colmap_relative_poses, read_colmap_model, read_poses_txt
from fmnet.pipeline.jobs import Job

__all__ = ["KnownPoses", "pose_source"]

log = logging.getLogger("fmnet.pipeline")


@dataclass(frozen=True)
class KnownPoses:
    """Where the poses of every job come from, checked.

    Attributes:
        origin: ``"auto"`` (the default: per target the best source, :mod:`fmnet.pipeline.auto`), ``"network"``
            (the network's own), ``"classic"``, ``"file"``, ``"colmap"`` or ``"given"`` (an array).
        per_job: per job, ``(N, 4, 4)`` float64 known poses, or None (computed per job).
        classic: the classic pose estimator (``baselines.classic.ClassicMethod``) with ``origin == "classic"``.
        auto: the :class:`fmnet.pipeline.auto.AutoConfig` with ``origin == "auto"``.
    """

    origin: str = "network"
    per_job: tuple[torch.Tensor | None, ...] = ()
    classic: Any = None
    auto: Any = None

    @property
    def has_units(self) -> bool:
        """True when the known translations have units (a file, a COLMAP model, an array): depth takes them."""
        return self.origin in ("file", "colmap", "given")

    def for_job(self, k: int, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor
                ) -> tuple[torch.Tensor | None, torch.Tensor | None, float | None]:
        """The known poses of job ``k``.

        Args:
            k: the job's index.
            source: ``(3, h, w)`` network-size source; ``targets``: ``(N, 3, h, w)``; ``K``: ``(3, 3)`` of them
                (only the classic pipeline looks at the images).

        Returns:
            ``(T_known (N, 4, 4) | None, known (N,) bool | None, scale | None)``: ``known`` None means all of
            ``T_known``; ``scale`` is the length of the first known translation (the depth's unit) where it has
            units.
        """
        if self.per_job and self.per_job[k] is not None:
            T = self.per_job[k]
            return T, None, float(T[0, :3, 3].norm())
        if self.classic is None:
            return None, None, None
        res = self.classic(source, targets, K.float())
        per_target = (res.get("info") or {}).get("targets") or []
        known = torch.tensor([not p.get("failed", True) for p in per_target], dtype=torch.bool)
        if not bool(known.any()):
            log.warning("--poses classic failed on every target; using the network's poses")
            return None, None, None
        if not bool(known.all()):
            log.warning("--poses classic failed on %d of %d target(s); those keep the network's pose",
                        int((~known).sum()), known.numel())
        T = torch.eye(4, dtype=torch.float64).repeat(known.numel(), 1, 1)
        T[:, :3, :3], T[:, :3, 3] = res["R"].double(), res["t"].double()
        return T, known, None


def pose_source(poses, jobs: list[Job], sizes: dict[Path, tuple[int, int]] | None = None,
                sequence: bool = False) -> KnownPoses:
    """Read and check :attr:`PipelineOptions.poses` for ``jobs`` (before the model loads).

    Args:
        poses: ``"auto"`` (or None: the default), ``"network"``, ``"classic"``, a ``poses.txt`` file, a COLMAP
            model folder, or an ``(N, 4, 4)`` array.
        jobs: the ``(source, targets)`` jobs.
        sizes: ``(W, H)`` of every image, to check the COLMAP cameras against.
        sequence: the jobs are a sequence (a file or an array of poses needs exactly one source).

    Returns:
        The checked :class:`KnownPoses`.

    Raises:
        ValueError: a count of poses that is not the targets', a zero first translation, several sources for a
            file or array, a COLMAP model without an image or with a camera of another size.
        FileNotFoundError: a missing file.
    """
    if poses is None or (isinstance(poses, str) and poses == "auto"):
        from fmnet.pipeline.auto import AutoConfig

        return KnownPoses("auto", auto=AutoConfig())
    if isinstance(poses, str) and poses == "network":
        return KnownPoses()
    if isinstance(poses, str) and poses == "classic":
        from baselines.classic import ClassicConfig, ClassicMethod

        return KnownPoses("classic", (), ClassicMethod(ClassicConfig(depth=False)))
    path_like = isinstance(poses, (str, os.PathLike))
    if path_like and Path(poses).is_dir():
        rec = read_colmap_model(poses)
        per_job = []
        for src, tgts in jobs:
            named = {p.name: sizes[p] for p in [src, *tgts]} if sizes else None
            T = colmap_relative_poses(poses, src.name, [p.name for p in tgts], image_sizes=named, rec=rec)
            if np.linalg.norm(T[0, :3, 3]) < 1e-9:
                raise ValueError(f"--poses {poses}: {src.name} and {tgts[0].name} are at the same position "
                                 "in the COLMAP model, so depth has no scale")
            per_job.append(torch.from_numpy(T))
        return KnownPoses("colmap", tuple(per_job))
    label = f"--poses {poses}" if path_like else "poses"
    if sequence or len(jobs) != 1:
        what = "--poses FILE" if path_like else "poses given as an array"
        raise ValueError(f"{what} needs exactly one source with its targets (not --sequence); use "
                         "--poses classic or a COLMAP model folder for several sources")
    if path_like:
        _, T = read_poses_txt(poses)
    else:
        T = np.asarray(poses, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"poses: expected an (N, 4, 4) array of T_tgt_src, got shape {T.shape}")
    n = len(jobs[0][1])
    if T.shape[0] != n:
        raise ValueError(f"{label}: {T.shape[0]} pose(s) for {n} target(s)")
    if np.linalg.norm(T[0, :3, 3]) < 1e-9:
        raise ValueError(f"{label}: the first target's translation is zero, so depth has no scale")
    return KnownPoses("file" if path_like else "given", (torch.from_numpy(np.ascontiguousarray(T)),))
