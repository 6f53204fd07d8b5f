"""``fmd reconstruct`` from Python: a folder of frames in, a trajectory, a COLMAP model, per-keyframe depth and a
fused point cloud out.

The stages, in order (each in its own module): keyframes by parallax (:mod:`~fmnet.reconstruct.keyframes`); for
each new keyframe the pair pose and the depth of the previous keyframe from the pipeline
(:func:`fmnet.run_pipeline`, poses :data:`~fmnet.reconstruct.DEFAULT_POSES`), chained with one scale
(:mod:`~fmnet.reconstruct.chain`); SIFT tracks and a pycolmap bundle adjustment (:mod:`~fmnet.reconstruct.refine`);
each keyframe's depth rescaled to the adjusted points it sees, measured again by a plane sweep over its
neighbouring keyframes with the refined poses (:mod:`~fmnet.reconstruct.sweep`; ``fuse_depth="network"`` fuses the
network's depth instead), then fused (:mod:`~fmnet.reconstruct.fuse`).

Frames are read one at a time; what is kept grows only with the keyframes' keypoints, poses and tracks (the
depth maps go to disk as soon as they are computed and are read back a few at a time). Ctrl-C stops the frame loop:
the keyframes done so far are written as a chained trajectory, a COLMAP model and a summary that lists the frames
not processed, then the ``KeyboardInterrupt`` is raised again.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fmnet.reconstruct.chain import ChainedTrajectory, scale_from_overlap, scale_from_points, two_view_depths
from fmnet.reconstruct.fuse import fuse_depth_maps
from fmnet.reconstruct.keyframes import KeyframeSelector
from fmnet.reconstruct.options import ReconstructOptions, pair_depth, pipeline_poses
from fmnet.reconstruct.outputs import (SUMMARY_KIND, check_output_folder, prepare_output_folder, write_json_atomic,
                                       write_model_atomic, write_trajectory)
from fmnet.reconstruct.refine import TrackBuilder, bundle_adjust
from fmnet.reconstruct.sweep import sweep_keyframes
from fmnet.reconstruct.trajectory_eval import frame_timestamp, umeyama_alignment

__all__ = ["ReconstructResult", "reconstruct", "list_frames"]

log = logging.getLogger("fmnet.reconstruct")


@dataclass
class ReconstructResult:
    """What a reconstruction gives.

    Attributes:
        names: the keyframes' file names; ``indices``: their positions in the input; ``timestamps``: their
            timestamps in ``trajectory.txt``.
        cam2world: ``(N, 4, 4)`` keyframe poses (after the refinement); ``cam2world_chained``: before it.
        frames: per input frame ``{"index", "name", "status": "keyframe" | "skipped", "reason", ...}``.
        points: ``(M, 3)`` the fused cloud; ``colors``: ``(M, 3)`` uint8.
        mean_reprojection_error: the COLMAP model's (pixels; NaN when nothing was refined).
        summary: the contents of ``summary.json``.
        out: the output folder (None without one).
        interrupted: True when Ctrl-C stopped the frame loop.
    """

    names: list[str]
    indices: list[int]
    timestamps: list[float]
    cam2world: np.ndarray
    cam2world_chained: np.ndarray
    frames: list[dict]
    points: np.ndarray
    colors: np.ndarray
    mean_reprojection_error: float
    summary: dict[str, Any] = field(default_factory=dict)
    out: Path | None = None
    interrupted: bool = False


def list_frames(frames: str | os.PathLike | Sequence[str | os.PathLike], glob: str | None = None) -> list[Path]:
    """The frames of a folder (natural order, ``glob`` on the names) or a list of files.

    Raises:
        FileNotFoundError: a missing folder or file.
        ValueError: fewer than 2 frames.
    """
    from fmnet.io import list_images

    if isinstance(frames, (str, os.PathLike)):
        paths = list_images(frames, glob)
    else:
        paths = [Path(p) for p in frames]
        for p in paths:
            if not p.is_file():
                raise FileNotFoundError(f"frame {str(p)!r} does not exist")
    if len(paths) < 2:
        raise ValueError(f"a reconstruction needs at least 2 frames, got {len(paths)}")
    return paths


def _uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


@dataclass
class _Keyframe:
    index: int
    name: str
    path: Path
    folder: Path | None = None
    depth_path: Path | None = None
    scale_source: str = ""
    depth_written_scale: float = 1.0  # the chain scale the written depth carries
    valid_fraction: float = float("nan")
    median_depth: float = float("nan")
    depth: np.ndarray | None = None  # held only without an output folder
    sweep_path: Path | None = None  # the plane sweep's depth (final units), on disk
    sweep_depth: np.ndarray | None = None  # held only without an output folder
    sweep_valid_fraction: float | None = None
    keypoint_depth: np.ndarray | None = None  # the written depth at the keyframe's SIFT keypoints (chain's units)

    @property
    def has_depth(self) -> bool:
        return self.depth_path is not None or self.depth is not None


class _Run:
    """State of one reconstruction (what Ctrl-C must leave consistent)."""

    def __init__(self, paths: list[Path], out: Path | None, options: ReconstructOptions, model, progress: bool):
        from fmnet.io import read_image, read_image_size
        from fmnet.pipeline import PipelineOptions, camera_from_spec, check_camera

        self.paths, self.out, self.options, self.progress = paths, out, options, progress
        self.K, cam_size = camera_from_spec(options.intrinsics, options.colmap, image_name=paths[0].name)
        self.size = read_image_size(paths[0])
        for p in paths[1:]:
            s = read_image_size(p)
            if s != self.size:
                raise ValueError(f"frame {str(p)!r} is {s[0]}x{s[1]}, the first frame {self.size[0]}x{self.size[1]}: "
                                 "all frames of a sequence must have one size")
        check_camera(self.K, cam_size, self.size, paths[0].name,
                     str(options.colmap if options.intrinsics is None else options.intrinsics))
        self.poses_value, self.poses_used = pipeline_poses(options.poses)
        # the pair's own plane sweep (PipelineOptions.depth="fused") is not run where the keyframes are swept again
        # over their neighbours with the refined poses (fuse_depth="sweep"): the fused cloud never sees it, and the
        # chain's scale and the depth scales need the network's depth only (docs/reconstruct.md)
        self.pipe_options = PipelineOptions(intrinsics=self.K, weights=options.weights, size=options.size,
                                            device=options.device, precision=options.precision,
                                            poses=self.poses_value, depth=pair_depth(options.fuse_depth),
                                            motion_prior=options.motion_prior, derotate=options.derotate)
        self.known = None
        if options.known_poses is not None:
            from fmnet.reconstruct.trajectory_eval import read_ground_truth

            self.known = read_ground_truth(options.known_poses)
        if model is None:
            from fmnet.pipeline import load_model, resolve_device

            model, _ = load_model(options.weights, device=resolve_device(options.device))
        self.model = model
        self.read_image = read_image
        self.selector = KeyframeSelector(options.keyframes, self.size[0])
        self.tracks = TrackBuilder(self.K, window=options.window)
        self.chain = ChainedTrajectory()
        self.keyframes: list[_Keyframe] = []
        self.model_depth: np.ndarray | None = None  # the last keyframe pair's depth of its source, model scale
        # the last keyframe's keypoints triangulated with the pair before it, model scale (NaN: none)
        self.model_keypoint_depth: np.ndarray | None = None
        self.processed = 0
        self.timing = {"keyframes_s": 0.0, "pairs_s": 0.0, "refine_s": 0.0, "sweep_s": 0.0, "fuse_s": 0.0}

    # -- pairs -----------------------------------------------------------------------------------------------
    def _pair(self, src: _Keyframe, tgt: _Keyframe):
        from fmnet.pipeline import run_pipeline

        [r] = run_pipeline([src.path, tgt.path], out=None, options=self.pipe_options, model=self.model)
        return r

    def _write_keyframe(self, kf: _Keyframe, r, scale: float, target: _Keyframe,
                        depth_scale: float | None = None) -> None:
        """Write ``kf``'s pair result: the pose's translation times ``scale``, the depth times ``depth_scale``
        (default ``scale``)."""
        depth_scale = scale if depth_scale is None else depth_scale
        depth = (r.depth[0].numpy() * depth_scale).astype(np.float32)
        kf.depth_written_scale = depth_scale
        kp = self.tracks.keypoints[self.keyframes.index(kf)]
        uv = np.clip(np.round(kp).astype(np.int64), 0, [depth.shape[1] - 1, depth.shape[0] - 1]).reshape(-1, 2)
        kf.keypoint_depth = depth[uv[:, 1], uv[:, 0]].astype(np.float64)  # the bundle adjustment's first points
        kf.valid_fraction = float(r.valid.float().mean())
        d = depth[depth > 0]
        kf.median_depth = float(np.median(d)) if d.size else float("nan")
        if self.out is None:
            kf.depth = depth
            return
        from fmnet.io import tensor_from_image, write_prediction

        T = r.T_tgt_src.clone()
        T[:, :3, 3] *= scale
        unit = "metre" if self.options.baseline is not None else "units of the first keyframe pair's translation"
        kf.folder = self.out / "keyframes" / Path(kf.name).stem
        summary = {"keyframe_of": SUMMARY_KIND, "pair_target": target.name, "poses_from": r.poses_from,
                   "chain_scale": scale, "chain_depth_scale": depth_scale,
                   **{k: v for k, v in r.summary.items() if k != "per_target"}}
        files = write_prediction(kf.folder, tensor_from_image(self.read_image(kf.path)), r.K, depth,
                                 r.flows, T, source_name=kf.name, target_names=[target.name], unit=unit,
                                 valid=r.valid[0], summary=summary, colmap_points=0,
                                 files=self.options.keyframe_files)
        kf.depth_path = Path(files["depth_npy"])

    def _depth(self, kf: _Keyframe) -> np.ndarray:
        if kf.depth_path is None:
            return kf.depth
        return np.load(kf.depth_path).reshape(self.size[1], self.size[0])

    def add_keyframe(self, index: int, name: str, image: np.ndarray, features) -> None:
        kf = _Keyframe(index, name, self.paths[index])
        self.tracks.add(features.keypoints, features.descriptors, image)
        self.keyframes.append(kf)
        if len(self.keyframes) == 1:
            return
        prev = self.keyframes[-2]
        t0 = time.perf_counter()
        r = self._pair(prev, kf)
        D = r.depth[0].numpy().astype(np.float64)
        T = r.T_tgt_src[0].numpy().astype(np.float64)
        # the pair's verified SIFT matches triangulated with its pose (the pair's unit)
        m = self.tracks.newest_matches
        kp_prev, kp_kf = self.tracks.keypoints[-2], self.tracks.keypoints[-1]
        z_prev, z_kf, ok = two_view_depths(kp_prev[m[:, 0]], kp_kf[m[:, 1]], self.K, T)
        if len(self.keyframes) == 2:
            scale, source = (self.options.baseline or 1.0), "first pair"
        else:
            scale, source = self._pair_scale(prev, D, z_prev, ok, m)
        # the depth in the model's scale: where the triangulated keypoints determine it, their median ratio to the
        # network's depth (the network's depth of a pair can be off in scale from the pair's translation); else the
        # translation's scale
        uv = np.clip(np.round(kp_prev[m[ok, 0]]).astype(np.int64), 0, [D.shape[1] - 1, D.shape[0] - 1]).reshape(-1, 2)
        d_scale, _ = (scale_from_points(z_prev[ok] * scale, D[uv[:, 1], uv[:, 0]])
                      if source.startswith(("first pair", "triangulated")) else (None, 0))
        d_scale = scale if d_scale is None else d_scale
        self.chain.add_pair(T, scale, source)
        prev.scale_source = source
        self._write_keyframe(prev, r, scale, kf, depth_scale=d_scale)
        self.model_depth = D * d_scale
        self.model_keypoint_depth = np.full(len(kp_kf), np.nan)
        self.model_keypoint_depth[m[ok, 1]] = z_kf[ok] * scale
        self.timing["pairs_s"] += time.perf_counter() - t0

    def _pair_scale(self, prev: _Keyframe, D: np.ndarray, z_prev: np.ndarray, ok: np.ndarray, m: np.ndarray
                    ) -> tuple[float, str]:
        """The scale of the pair ``(prev, new)``: from the keypoints of ``prev`` triangulated by both the pair before
        (model scale) and this one (the pair's unit) where at least 20 are (geometry alone, the three-view scale),
        else from the overlap of the network's depth with the model's, else the previous pair's."""
        z_model = self.model_keypoint_depth
        if z_model is not None and len(m):
            s_tri, n_tri = scale_from_points(z_model[m[ok, 0]], z_prev[ok])
        else:
            s_tri, n_tri = None, 0
        T_prev = np.linalg.inv(self.chain.cam2world[-1]) @ self.chain.cam2world[-2]  # X_prev-kf = T X_prev-prev
        s_ov, n = scale_from_overlap(self.model_depth, self.K, T_prev, D)
        if s_tri is not None:
            if s_ov is not None and abs(np.log(s_ov / s_tri)) > np.log(1.25):
                log.info("keyframe %s: the depth overlap's scale is %.2fx the triangulated keypoints'; the "
                         "keypoints' is kept", prev.name, s_ov / s_tri)
            return s_tri, f"triangulated keypoints ({n_tri})"
        if s_ov is not None:
            return s_ov, f"depth overlap ({n} px)"
        log.warning("keyframe %s: the depth overlaps the model in %d px only and %d keypoints are triangulated by "
                    "both pairs; keeping the previous pair's scale", prev.name, n, n_tri)
        return self.chain.scales[-1], f"previous pair's (overlap only {n} px)"

    def finish_last(self) -> None:
        """The last keyframe's depth, from a pair with the keyframe before it (scale: their chained distance)."""
        if len(self.keyframes) < 2:
            return
        last, prev = self.keyframes[-1], self.keyframes[-2]
        t0 = time.perf_counter()
        r = self._pair(last, prev)
        dist = float(np.linalg.norm(self.chain.cam2world[-1][:3, 3] - self.chain.cam2world[-2][:3, 3]))
        t_len = float(r.T_tgt_src[0, :3, 3].norm())
        scale = dist / t_len if t_len > 0 else self.chain.scales[-1]
        last.scale_source = "chained distance to the previous keyframe"
        self._write_keyframe(last, r, scale, prev)
        self.timing["pairs_s"] += time.perf_counter() - t0

    # -- frames ----------------------------------------------------------------------------------------------
    def run_frames(self) -> bool:
        """The frame loop; returns True when Ctrl-C interrupted it."""
        from tqdm import tqdm

        bar = tqdm(total=len(self.paths), desc="fmd reconstruct", unit="frame", disable=not self.progress)
        try:
            for i, path in enumerate(self.paths):
                t0 = time.perf_counter()
                image = _uint8(self.read_image(path))
                new = self.selector.add(i, path.name, image)
                self.timing["keyframes_s"] += time.perf_counter() - t0
                for index, name, img, feats in new:
                    self.add_keyframe(index, name, img, feats)
                self.processed = i + 1
                bar.update(1)
                bar.set_postfix(keyframes=len(self.keyframes))
        except KeyboardInterrupt:
            log.warning("interrupted after %d of %d frames: writing the %d keyframes done so far",
                        self.processed, len(self.paths), len(self.keyframes))
            return True
        finally:
            bar.close()
        self.selector.finish()
        return False

    # -- refinement, scale, fusion ---------------------------------------------------------------------------
    def _posed_keyframes(self) -> list[_Keyframe]:
        """The keyframes with a pose (an interrupted pair has none)."""
        return self.keyframes[: len(self.chain.cam2world)]

    def refine(self, enabled: bool):
        kfs = self._posed_keyframes()
        chained = self.chain.as_array()
        names = [k.name for k in kfs]
        t0 = time.perf_counter()
        tracks = self.tracks.tracks()
        tracks = [t[t[:, 0] < len(kfs)] for t in tracks]
        tracks = [t for t in tracks if len(t) >= 2]
        min_points = 30 if enabled else 10 ** 9
        ba = bundle_adjust(self.K, self.size, names, chained, self.tracks.keypoints[: len(kfs)], tracks,
                           self.tracks.colors[: len(kfs)], min_points=min_points,
                           keypoint_depths=[k.keypoint_depth for k in kfs],
                           refine_intrinsics=self.options.refine_intrinsics) if len(kfs) >= 2 else None
        self.timing["refine_s"] = time.perf_counter() - t0
        return chained, ba

    def normalise(self, cam2world: np.ndarray, ba) -> tuple[float, np.ndarray, np.ndarray]:
        """The similarity that puts the first keyframe at the origin with the chain's first step length (or the
        known poses' frame): returns ``(s, R, t)`` with ``X_new = s R X + t``."""
        c = cam2world[:, :3, 3]
        if self.known is not None:
            ts = [frame_timestamp(k.name, k.index) for k in self._posed_keyframes()]
            from fmnet.reconstruct.trajectory_eval import associate_timestamps

            ei, gi = associate_timestamps(np.array(ts), self.known[0], 0.02)
            if len(ei) < 3:
                raise ValueError(f"--known-poses {self.options.known_poses}: only {len(ei)} keyframes have a known "
                                 "pose (3 are needed to align); do the timestamps match the frames?")
            return umeyama_alignment(c[ei], self.known[1][gi, :3, 3])
        W0 = np.linalg.inv(cam2world[0])
        R, t = W0[:3, :3], W0[:3, 3]
        step = float(np.linalg.norm(c[1] - c[0])) if len(c) > 1 else 0.0
        want = self.chain.scales[0] if self.chain.scales else 1.0
        s = want / step if step > 1e-12 else 1.0
        return s, R, s * t

    def depth_scales(self, cam2world: np.ndarray, ba, sim) -> list[float]:
        """Per keyframe, the factor from its written depth to the final trajectory's units: the median ratio of
        the adjusted points' depth to the keyframe's depth at their keypoints (the chain's scale times the
        normalisation where fewer than 20 points are seen)."""
        s = sim[0]
        kfs = self._posed_keyframes()
        out = []
        per_kf: list[list] = [[] for _ in kfs]
        if ba is not None and ba.ok:
            for X, tr in zip(ba.points, ba.tracks):
                for kf, kp in tr:
                    per_kf[int(kf)].append((X, int(kp)))
        w2c = np.linalg.inv(cam2world)
        for i, kf in enumerate(kfs):
            factor = None
            if per_kf[i] and kf.has_depth:
                D = self._depth(kf)
                X = np.array([p for p, _ in per_kf[i]])
                uv = np.round(self.tracks.keypoints[i][[k for _, k in per_kf[i]]]).astype(int)
                uv = np.clip(uv, 0, [self.size[0] - 1, self.size[1] - 1])
                z = (X @ w2c[i, :3, :3].T + w2c[i, :3, 3])[:, 2] * s
                d = D[uv[:, 1], uv[:, 0]]
                ok = (d > 0) & (z > 0)
                if ok.sum() >= 20:
                    factor = float(np.median(z[ok] / d[ok]))
            out.append(factor)
        return [f if f is not None else s for f in out]

    def sweep_depths(self, cam2world: np.ndarray, idx: list[int], scales: list[float]) -> list[str]:
        """Each keyframe ``idx[a]``'s depth by a plane sweep over its neighbours among ``idx`` with the poses
        ``cam2world`` (final units), kept on disk (or in memory without an output folder); returns per keyframe the
        depth the fusion uses: ``"sweep"``, or ``"network"`` where the sweep could not run."""
        kfs = self._posed_keyframes()
        used = []
        for a, d, why in sweep_keyframes(lambda a: _uint8(self.read_image(kfs[idx[a]].path)),
                                         lambda a: self._depth(kfs[idx[a]]) * scales[idx[a]], self.K,
                                         cam2world[idx], self.options.sweep, self.progress):
            kf = kfs[idx[a]]
            if d is None:
                log.warning("keyframe %s: no plane sweep (%s); its network depth is fused", kf.name, why)
                used.append("network")
                continue
            kf.sweep_valid_fraction = float((d > 0).mean())
            if kf.folder is not None:
                kf.sweep_path = kf.folder / "depth_sweep.npy"
                tmp = kf.folder / "depth_sweep.tmp.npy"
                np.save(tmp, d)
                os.replace(tmp, kf.sweep_path)
            else:
                kf.sweep_depth = d
            used.append("sweep")
        return used

    def fusion_depth(self, kf: _Keyframe, scale: float) -> np.ndarray:
        """The depth the fusion takes for ``kf`` in final units: the sweep's where there is one, else the
        network's times ``scale``."""
        if kf.sweep_path is not None:
            return np.load(kf.sweep_path)
        if kf.sweep_depth is not None:
            return kf.sweep_depth
        return self._depth(kf) * scale


def _apply(sim, cam2world: np.ndarray) -> np.ndarray:
    s, R, t = sim
    out = cam2world.copy()
    out[:, :3, :3] = R @ cam2world[:, :3, :3]
    out[:, :3, 3] = (s * (cam2world[:, :3, 3] @ R.T)) + t
    return out


def reconstruct(frames: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike | None = None,
                options: ReconstructOptions | None = None, model=None, progress: bool = False) -> ReconstructResult:
    """Trajectory, COLMAP model, per-keyframe depth and a fused cloud of a sequence of frames (``fmd reconstruct``).

    Args:
        frames: a folder of frames (natural order; ``options.glob`` picks some) or a list of image files.
        out: the output folder (created; an earlier reconstruction there is replaced; a non-empty folder that is
            not one is refused); None = results in memory only.
        options: :class:`ReconstructOptions` (the camera is required: ``intrinsics`` or ``colmap``).
        model: an :class:`fmnet.FMD` to use instead of loading ``options.weights``.
        progress: show a progress bar over the frames.

    Returns:
        :class:`ReconstructResult`.

    Raises:
        ValueError: a bad option, camera, frame (unreadable, of another size) or output folder, fewer than 2 frames
            or no two keyframes (the message says why each frame was skipped).
        FileNotFoundError: a missing folder, frame, camera or pose file.
        KeyboardInterrupt: after writing the partial result of an interrupted run.
    """
    options = options or ReconstructOptions()
    t_start = time.perf_counter()
    paths = list_frames(frames, options.glob)
    if options.max_frames is not None:
        paths = paths[: options.max_frames]
    if out is not None:
        check_output_folder(out)  # before the model loads
    run = _Run(paths, None, options, model, progress)
    run.out = prepare_output_folder(out) if out is not None else None
    interrupted = run.run_frames()
    if not interrupted:
        if len(run.keyframes) < 2:
            reasons = "; ".join(f"{d.name}: {d.reason}" for d in run.selector.decisions.values() if d.reason)
            raise ValueError(f"fewer than 2 keyframes among {len(paths)} frames ({reasons[:500]})")
        try:
            run.finish_last()
        except KeyboardInterrupt:
            interrupted = True
        except (ValueError, RuntimeError) as exc:  # the last keyframe then has no depth; the rest stands
            log.warning("the last keyframe's depth failed: %s", exc)
    kfs = run._posed_keyframes()
    if len(kfs) < 2:
        if interrupted:
            raise KeyboardInterrupt
        raise ValueError("no keyframe pair could be posed")
    chained, ba = run.refine(enabled=options.refine and not interrupted)
    refined = ba.cam2world if (ba is not None and ba.ok) else chained
    K_given = run.K.copy()
    if options.refine_intrinsics and ba is not None and ba.ok and ba.intrinsics_rejected is None:
        # the sweep, the fusion and the files use them
        run.K = np.asarray(ba.K, dtype=np.float64)
        log.info("intrinsics refined by the bundle adjustment: fx %.2f fy %.2f cx %.2f cy %.2f (given %.2f %.2f "
                 "%.2f %.2f)", run.K[0, 0], run.K[1, 1], run.K[0, 2], run.K[1, 2], K_given[0, 0], K_given[1, 1],
                 K_given[0, 2], K_given[1, 2])
    sim = run.normalise(refined, ba)
    final = _apply(sim, refined)
    chained_n = _apply(run.normalise(chained, None), chained)
    if ba is not None:
        ba.reconstruction.transform(_sim3d(sim))
    scales = run.depth_scales(refined, ba, sim)
    names = [k.name for k in kfs]
    stamps = [frame_timestamp(k.name, k.index) for k in kfs]
    points = np.zeros((0, 3), np.float32)
    colors = np.zeros((0, 3), np.uint8)
    fusion_stats: dict = {}
    with_depth = [i for i, k in enumerate(kfs) if k.has_depth]
    fused_from: list[str] = []
    if not interrupted and len(with_depth) >= 2:
        try:
            if options.fuse_depth == "sweep":
                t0 = time.perf_counter()
                fused_from = run.sweep_depths(final, with_depth, scales)
                run.timing["sweep_s"] = time.perf_counter() - t0
            else:
                fused_from = ["network"] * len(with_depth)
            t0 = time.perf_counter()

            def load(j: int):
                i = with_depth[j]
                return run.fusion_depth(kfs[i], scales[i]), _uint8(run.read_image(kfs[i].path))

            points, colors, fusion_stats = fuse_depth_maps(load, run.K, final[with_depth], options.fusion)
            fusion_stats["keyframes"] = [kfs[i].name for i in with_depth]
            fusion_stats["depth"] = fused_from
            run.timing["fuse_s"] = time.perf_counter() - t0
        except KeyboardInterrupt:  # the sweep takes a while: the trajectory and the model are kept, no cloud
            log.warning("interrupted in the plane sweep / fusion: writing the trajectory and the model, no fused "
                        "cloud")
            interrupted = True
    mre = (float(ba.reconstruction.compute_mean_reprojection_error())
           if (ba is not None and ba.reconstruction.num_points3D() > 0) else float("nan"))
    frames_info = []
    for i, p in enumerate(paths):
        d = run.selector.decisions.get(i)
        if d is None:
            frames_info.append({"index": i, "name": p.name, "status": "skipped",
                                "reason": "not processed: interrupted (Ctrl-C)"})
            continue
        posed = d.keyframe and any(k.index == i for k in kfs)
        entry = {"index": i, "name": p.name, "status": "keyframe" if posed else "skipped",
                 "reason": None if posed else (d.reason or "interrupted before its pair was posed"),
                 "parallax_px": d.parallax_px, "num_matches": d.num_matches}
        frames_info.append(entry)
    elapsed = time.perf_counter() - t_start
    summary = {
        "kind": SUMMARY_KIND,
        "interrupted": interrupted,
        "num_frames": len(paths),
        "num_processed": run.processed,
        "num_keyframes": len(kfs),
        "num_skipped": sum(f["status"] == "skipped" for f in frames_info),
        "poses_requested": options.poses,
        "poses_used": run.poses_used,
        "units": ("metre" if options.baseline is not None else
                  "the known poses' units" if run.known is not None else
                  "the first keyframe pair's distance = 1"),
        "image_size": list(run.size),
        "K": run.K.tolist(),
        "K_given": K_given.tolist(),
        "refinement": {
            "bundle_adjustment": bool(ba is not None and ba.ok),
            "intrinsics_refined": bool(options.refine_intrinsics and ba is not None and ba.ok
                                       and ba.intrinsics_rejected is None),
            "intrinsics_rejected": ba.intrinsics_rejected if ba is not None else None,
            "mean_reprojection_error_px": mre,
            "initial_reprojection_error_px": float(ba.initial_reprojection_error) if ba is not None else None,
            "num_points": int(len(ba.points)) if ba is not None else 0,
            "num_observations": int(ba.num_observations) if ba is not None else 0,
            "num_tracks": int(ba.num_tracks) if ba is not None else 0,
            "pair_inliers": {f"{a}-{b}": n for (a, b), n in run.tracks.pair_inliers.items()},
        },
        "alignment": {"scale": float(sim[0]), "to": "known poses" if run.known is not None else "first keyframe"},
        "fusion": ({**fusion_stats, "config": options.fusion.__dict__,
                    "sweep": options.sweep.__dict__ if options.fuse_depth == "sweep" else None}
                   if fusion_stats else None),
        "keyframes": [{"index": k.index, "name": k.name, "timestamp": ts, "scale_source": k.scale_source,
                       "depth_scale": float(f), "folder": str(k.folder.relative_to(run.out)) if k.folder else None,
                       "valid_fraction": k.valid_fraction, "sweep_valid_fraction": k.sweep_valid_fraction}
                      for k, ts, f in zip(kfs, stamps, scales)],
        "frames": frames_info,
        "timing_s": {**run.timing, "total": elapsed, "per_frame": elapsed / max(run.processed, 1)},
        "options": options.to_dict(),
    }
    result = ReconstructResult(names=names, indices=[k.index for k in kfs], timestamps=stamps, cam2world=final,
                               cam2world_chained=chained_n, frames=frames_info, points=points, colors=colors,
                               mean_reprojection_error=mre, summary=summary, out=run.out, interrupted=interrupted)
    if run.out is not None:
        _write(run, result, ba)
    log.info("%d keyframes of %d frames, mean reprojection error %.3f px, %d fused points, %.2f s per frame",
             len(kfs), len(paths), mre, len(points), summary["timing_s"]["per_frame"])
    if interrupted:
        raise KeyboardInterrupt
    return result


def _sim3d(sim):
    import pycolmap

    s, R, t = sim
    return pycolmap.Sim3d(float(s), pycolmap.Rotation3d(np.ascontiguousarray(R)), np.asarray(t, dtype=np.float64))


def _write(run: _Run, result: ReconstructResult, ba) -> None:
    from fmnet.io import write_ply

    out = run.out
    write_trajectory(out / "trajectory.txt", result.timestamps, result.cam2world, result.names)
    write_trajectory(out / "trajectory_chained.txt", result.timestamps, result.cam2world_chained, result.names)
    if ba is not None:
        write_model_atomic(out / "colmap", ba.reconstruction)
    if len(result.points):
        write_ply(out / "fused.ply", result.points, result.colors)
    write_json_atomic(out / "summary.json", result.summary)
