"""The inference pipeline: images or a folder in, depth, flow and poses per source out, in memory and on disk.

``run_pipeline(images, out, options)`` is ``fmd infer`` without the command line: every input is checked first
(images, camera, poses, output folder, memory), then the model loads, every source runs once through
:func:`fmnet.pipeline.predict_views` at the network size, and depth, validity and flow come back at the images' own
resolution. With ``out``, each source's files (:func:`fmnet.io.write_prediction`) are written atomically into
``out/<source stem>/``, ``summary.json`` last.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fmgeo import rotation_error_deg, scale_intrinsics
from fmnet.io import tensor_from_image, upsample_prediction, write_prediction
from fmnet.model import rotation_sigma_deg
from fmnet.pipeline.auto import auto_job, sweep_fused_depth, sweep_validity
from fmnet.pipeline.camera import camera_from_spec, check_camera
from fmnet.pipeline.jobs import FrameCache, Job, folder_names, make_jobs
from fmnet.pipeline.options import DEFAULT_PIXELS, PipelineOptions
from fmnet.pipeline.poses import KnownPoses, pose_source
from fmnet.pipeline.predict import predict_views
from fmnet.pipeline.resources import check_memory, check_output_folder, resolve_device
from fmnet.pipeline.validity import OBSERVABILITY_MAX_SIDE, source_validity
from fmnet.pipeline.weights import network_size_for

__all__ = ["SourceResult", "run_pipeline", "iter_pipeline"]

log = logging.getLogger("fmnet.pipeline")


@dataclass
class SourceResult:
    """What the pipeline gives for one source, at the resolution of the source image on disk.

    Attributes:
        source: the source image's path; ``targets``: its target images' paths, in order.
        name: the source's output folder name (its stem, numbered when stems repeat).
        depth: ``(1, H, W)`` float32 z-depth of the source camera in :attr:`depth_unit`, 0 where not ``valid``
            (as ``depth.npy`` holds it).
        valid: ``(1, H, W)`` bool, pixels whose depth the motion determines (usable parallax).
        flows: ``(N, 2, H, W)`` float32 source -> target flow in pixels of the source image.
        T_tgt_src: ``(N, 4, 4)`` float64 poses (``X_tgt = R X_src + t``) in :attr:`depth_unit`.
        K: ``(3, 3)`` float64 intrinsics of the source image's pixels.
        image_size: ``(W, H)`` of the source image; ``network_size``: ``(w, h)`` the network ran at.
        unit: what a depth or translation of 1 is (``"metre"`` with a baseline or poses with units, else
            ``"unit-length translation"``), as in ``poses.txt``; ``depth_unit``: the same in words.
        poses_from: ``"auto"``, ``"network"``, ``"classic"``, ``"file"``, ``"colmap"`` or ``"given"``: the
            ``poses`` option; :attr:`pose_sources` says where each target's pose came from.
        summary: the entries of ``summary.json`` about this source (sizes, units, validity, parallax, per target
            its valid fraction, parallax, rotation and translation, the warnings).
        warnings: the warnings about this source (also logged).
        folder: where its files were written (``out / name``), or None without ``out``.
        files: the paths :func:`fmnet.io.write_prediction` returned, or None without ``out``.
    """

    source: Path
    targets: list[Path]
    name: str
    depth: torch.Tensor
    valid: torch.Tensor
    flows: torch.Tensor
    T_tgt_src: torch.Tensor
    K: torch.Tensor
    image_size: tuple[int, int]
    network_size: tuple[int, int]
    unit: str
    depth_unit: str
    poses_from: str
    summary: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    folder: Path | None = None
    files: dict[str, Any] | None = None

    @property
    def valid_fraction(self) -> float:
        """Share of the source's pixels with a valid depth."""
        return float(self.valid.float().mean())

    @property
    def median_depth(self) -> float:
        """Median depth of the valid pixels (NaN when none is valid)."""
        d = self.depth[self.valid]
        return float(d.median()) if d.numel() else float("nan")

    @property
    def pose_sources(self) -> list[str]:
        """Where each target's pose came from: ``"classic"``, ``"joint"``, ``"network"`` (with ``--poses auto``,
        the per-target record in :attr:`summary` ``["per_target"]`` also has ``inliers``, ``matches``,
        ``confidence``, ``observable`` and why earlier sources were ``rejected``), or the ``poses`` option's
        origin (``"file"``, ``"colmap"``, ``"given"``)."""
        return [str(t.get("pose_source", self.poses_from)) for t in self.summary["per_target"]]

    @property
    def pose_confidences(self) -> list[float | None]:
        """Per target, the share of correspondences its pose explains (``--poses auto``; None otherwise)."""
        return [t.get("confidence") for t in self.summary["per_target"]]

    @property
    def rotation_deg(self) -> list[float]:
        """Rotation angle to each target, degrees."""
        return [float(t["rotation_deg"]) for t in self.summary["per_target"]]


@dataclass
class _Plan:
    """Everything checked before the model loads, and the model."""

    options: PipelineOptions
    jobs: list[Job]
    names: list[str]
    frames: FrameCache
    K_disk: np.ndarray
    poses: KnownPoses
    out: Path | None
    model: Any


def _prepare(images, out, options: PipelineOptions, model) -> _Plan:
    jobs = make_jobs(images, source=options.source, sequence=options.sequence,
                     neighbours=options.targets_per_source, pattern=options.glob)
    # every input is checked before the model loads: the camera, every image, the poses, the output folder
    K_disk, cam_size = camera_from_spec(options.intrinsics, options.colmap, image_name=jobs[0][0].name,
                                        image_names=list(dict.fromkeys(p.name for s, ts in jobs for p in (s, *ts))))
    device = resolve_device(options.device) if model is None else next(model.parameters()).device
    train_size = network_size_for(options.weights)
    pixels = train_size[0] * train_size[1] if train_size else DEFAULT_PIXELS
    frames = FrameCache(options.size, pixels, capacity=2 * options.targets_per_source + 4)
    for path in dict.fromkeys(p for src, tgts in jobs for p in (src, *tgts)):
        frames.check(path)
    check_camera(K_disk, cam_size, frames.first[1], jobs[0][0].name, options.camera)
    poses = pose_source(options.poses, jobs, frames.sizes, sequence=options.sequence)
    max_targets = max(len(t) for _, t in jobs)
    biggest = max(frames.sizes.values(), key=lambda s: s[0] * s[1])
    check_memory(frames.net_size, biggest, max_targets, device)
    out = check_output_folder(out) if out is not None else None
    names = folder_names(jobs, out)  # safe, unique, and replaceable where they exist: before any work
    if model is None:
        from fmnet.model import load_any_model

        model = load_any_model(options.weights, device=device)
    return _Plan(options, jobs, names, frames, K_disk, poses, out, model)


def _run_job(plan: _Plan, k: int) -> SourceResult:
    options, frames = plan.options, plan.frames
    (src, tgts), name = plan.jobs[k], plan.names[k]
    metric = options.baseline is not None or plan.poses.has_units
    unit = "metre" if metric else "unit-length translation"
    depth_unit = ("metres" if options.baseline is not None else "units of the --poses translations"
                  if plan.poses.has_units else "units of the first target's translation")
    net_w, net_h = frames.net_size
    W0, H0 = frames.first[1]
    K_net = scale_intrinsics(torch.as_tensor(plan.K_disk, dtype=torch.float64), net_w / W0, net_h / H0)
    source_t = tensor_from_image(frames.get(src))
    targets_t = tensor_from_image(np.stack([frames.get(p) for p in tgts]))
    names = [p.name for p in tgts]
    # full resolution: the source's own size, its K, the targets resized to it where they differ
    W, H = frames.sizes[src]
    K_full = scale_intrinsics(torch.as_tensor(plan.K_disk, dtype=torch.float64), W / W0, H / H0)
    src_full = tensor_from_image(frames.original(src))
    tgt_full = tensor_from_image(np.stack([frames.original(p, (W, H)) for p in tgts]))
    records = None
    if plan.poses.origin == "auto":
        depth, flows, T, records = auto_job(plan.model, source_t, targets_t, K_net, src_full, tgt_full, K_full,
                                            baseline=options.baseline, precision=options.precision,
                                            config=dataclasses.replace(plan.poses.auto, depth="network"),
                                            motion_prior=options.motion_prior, derotate=options.derotate)
        pose_records = [r.to_dict() for r in records]
    else:
        T_known, known, scale = plan.poses.for_job(k, source_t, targets_t, K_net)
        full = None if (W, H) == (net_w, net_h) else (src_full, tgt_full, K_full)
        depth, flows, T = predict_views(plan.model, source_t, targets_t, K_net, baseline=options.baseline or scale,
                                        T_known=T_known, known=known, precision=options.precision,
                                        motion_prior=options.motion_prior, derotate=options.derotate, full=full)
        given = plan.poses.origin
        pose_records = [{"pose_source": given if T_known is not None and (known is None or bool(known[i]))
                         else "network"} for i in range(len(tgts))]
    depth_from = {"network": 1.0}
    if options.depth == "fused" and pose_records[0]["pose_source"] != "network":
        depth, from_sweep = sweep_fused_depth(depth, source_t, targets_t, K_net, T, records, return_mask=True)
        share = float(from_sweep.float().mean())
        depth_from = {"plane_sweep": share, "network": 1.0 - share}
    # the classic pipeline's first half (auto) is the observability check on the same pixels: reuse its verdicts
    same_pixels = records is not None and max(src_full.shape[-2:]) <= OBSERVABILITY_MAX_SIDE
    valid, info, warnings = source_validity(flows, K_net, T, names, src.name, source_t, targets_t,
                                            originals=(src_full, tgt_full, K_full),
                                            observability=[r.observability for r in records] if same_pixels
                                            else None)
    if "plane_sweep" in depth_from:  # the sweep's pixels passed its own photometric checks along an observable pose
        valid = sweep_validity(valid, from_sweep, info)
    depth_full, flows_full, valid_full = upsample_prediction(depth, flows, valid, (W, H))
    R = T[:, :3, :3]
    angles = rotation_error_deg(R, torch.eye(3, dtype=R.dtype).expand_as(R))
    network = [rec.get("pose_source") == "network" for rec in pose_records]
    sigmas = rotation_sigma_deg(flows[None], K_net[None], R[None], T[None, :, :3, 3])[0] if any(network) else None
    for i, (entry, a, M, rec) in enumerate(zip(info["per_target"], angles, T, pose_records)):
        entry.update(rotation_deg=float(a), translation=M[:3, 3].tolist(), **rec)
        if sigmas is not None and network[i]:  # the network's pose: the rotation error to expect (FMDResult)
            entry["rotation_sigma_deg"] = float(sigmas[i])
        if rec.get("observable") is False and entry.get("translation_observable") is not False:
            warnings.append(f"{src.name} -> {entry.get('name', '?')}: translation unobservable (no pose source "
                            f"could solve it: {'; '.join(rec.get('rejected', {}).values())}); the network's pose "
                            "is kept and this target's depth is not reliable")
        elif rec.get("pose_source") == "network" and plan.poses.origin == "auto":
            log.info("%s -> %s: pose from the network (%s)", src.name, entry.get("name", "?"),
                     "; ".join(f"{k}: {v}" for k, v in rec.get("rejected", {}).items()))
    summary = {"image_size": [W, H], "network_size": [net_w, net_h], "poses_from": plan.poses.origin,
               "depth_from": depth_from, "depth_unit": depth_unit, "warnings": warnings, **info}
    result = SourceResult(source=src, targets=list(tgts), name=name, depth=depth_full, valid=valid_full,
                          flows=flows_full, T_tgt_src=T, K=K_full, image_size=(W, H), network_size=(net_w, net_h),
                          unit=unit, depth_unit=depth_unit, poses_from=plan.poses.origin, summary=summary,
                          warnings=list(warnings))
    if plan.out is not None:
        result.folder = plan.out / name
        result.files = write_prediction(result.folder, src_full, K_full, depth_full, flows_full, T,
                                        targets=tgt_full, source_name=src.name, target_names=names, unit=unit,
                                        valid=valid_full, summary=summary)
    return result


def iter_pipeline(images: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike | None = None,
                  options: PipelineOptions | None = None, model=None,
                  progress: bool = False) -> Iterator[SourceResult]:
    """:func:`run_pipeline`, one source at a time: for long sequences, where the results should not all be kept.

    Every input is checked and the model loaded when this is called (the errors of :func:`run_pipeline` are raised
    here, before anything is written); each step of the returned iterator runs and writes one source.

    Returns:
        An iterator of :class:`SourceResult`, one per source in the order of :func:`make_jobs`.
    """
    options = PipelineOptions() if options is None else options
    plan = _prepare(images, out, options, model)

    def results() -> Iterator[SourceResult]:
        from tqdm import tqdm

        for k in tqdm(range(len(plan.jobs)), desc="fmd infer", unit="source", disable=not progress):
            yield _run_job(plan, k)

    return results()


def run_pipeline(images: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike | None = None,
                 options: PipelineOptions | None = None, model=None, progress: bool = False) -> list[SourceResult]:
    """Depth, flow and relative poses for image files or a folder: ``fmd infer`` from Python.

    Args:
        images: ``[SOURCE, TARGET, ...]`` image files, or one folder (``options.source`` / ``glob`` /
            ``sequence`` say which images are sources and targets, as :func:`make_jobs`).
        out: a folder for the files of every source (``out/<source stem>/``, written into a temporary folder that
            replaces it when complete, ``summary.json`` last; a folder there that is not an fmd result is refused);
            None = results in memory only, nothing written.
        options: :class:`PipelineOptions` (the camera is required: ``intrinsics`` or ``colmap``).
        model: an :class:`fmnet.FMD` to use instead of loading ``options.weights`` (it stays on its device;
            ``options.weights`` still names the checkpoint whose training size sets the default network size).
        progress: show a tqdm progress bar over the sources.

    Returns:
        One :class:`SourceResult` per source, in the order of :func:`make_jobs`.

    Raises:
        ValueError: a bad option, camera, pose file, image (unreadable, too small, of another size) or output
            folder, too little memory: the message names the file or the ``fmd infer`` option at fault, and is
            raised before the model loads and before anything is written.
        FileNotFoundError: a missing image, camera file, pose file or checkpoint.
        OSError: a failure while writing (the source's earlier result, or nothing, stays in place).

    Example:
        >>> opts = PipelineOptions(intrinsics=(525, 525, 319.5, 239.5))  # doctest: +SKIP
        >>> [r] = run_pipeline(["left.png", "right.png"], options=opts)  # doctest: +SKIP
        >>> r.depth.shape, r.T_tgt_src.shape  # doctest: +SKIP
        (torch.Size([1, 480, 640]), torch.Size([1, 4, 4]))
    """
    return list(iter_pipeline(images, out, options, model, progress))
