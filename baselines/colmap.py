"""COLMAP (through pycolmap) as an evaluation method: SIFT, exhaustive matching, incremental mapping, sparse points.

pycolmap's dense stereo (PatchMatch) needs CUDA, so on the CPU the dense depth is the classic plane-sweep/SGM
(:func:`baselines.classic.plane_sweep_sgm`) run with COLMAP's poses; the accuracy of COLMAP's own sparse points is
reported separately (:func:`sparse_depth_accuracy`). Everything runs in a temporary workspace that is removed
afterwards. Poses are put in the project's convention: ``T_tgt_src`` (``X_t = R X_s + t``), pixel centres at
integer coordinates (COLMAP puts them at +0.5, so ``cx_colmap = cx + 0.5``), and the reconstruction's scale is
normalised so that the first target's translation has unit length.
"""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

import fmgeo
from baselines.classic._inputs import check_intrinsics_3x3
from baselines.classic.method import _check_inputs
from baselines.classic.plane_sweep import PlaneSweepConfig, plane_sweep_sgm

logger = logging.getLogger(__name__)


def _pycolmap():
    try:
        import pycolmap
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("baselines.colmap needs pycolmap (pip install pycolmap)") from e
    return pycolmap


@dataclass(frozen=True)
class ColmapConfig:
    """Options of :class:`ColmapMethod`.

    Attributes:
        max_num_features: SIFT features per image (COLMAP's extractor).
        init_min_num_inliers: two-view inliers the initial pair needs (COLMAP's default, 100, is for large images).
        init_min_tri_angle: median triangulation angle (degrees) the initial pair needs (COLMAP: 16, which rejects
            the 0.1-0.4 m indoor baselines of the evaluation).
        abs_pose_min_num_inliers: 2D-3D inliers to register a further image.
        num_threads: CPU threads for extraction, matching and mapping (-1 = all).
        seed: random seed of the mapper.
        quiet: silence COLMAP's log below ERROR while it runs.
        sweep: plane-sweep / SGM options of the dense depth.
        depth: compute dense depth.
        depth_percentiles: percentiles of the source's sparse-point depths that bound the sweep.
        depth_margin: the sweep covers ``[p_lo / margin, p_hi * margin]``.
    """

    max_num_features: int = 8192
    init_min_num_inliers: int = 30
    init_min_tri_angle: float = 2.0
    abs_pose_min_num_inliers: int = 15
    num_threads: int = -1
    seed: int = 0
    quiet: bool = True
    sweep: PlaneSweepConfig = field(default_factory=PlaneSweepConfig)
    depth: bool = True
    depth_percentiles: tuple = (2.0, 98.0)
    depth_margin: float = 1.5


def sparse_depth_accuracy(points_src: torch.Tensor, K: torch.Tensor, gt_depth: torch.Tensor) -> dict:
    """DeMoN depth metrics of sparse points against a ground-truth depth map.

    Each point (source camera frame) is projected with ``K``; the nearest pixel's ground truth is compared with the
    point's z after the optimal (least-squares) scale, through :func:`fmgeo.depth_metrics`.

    Args:
        points_src: ``(M, 3)`` points in the source camera frame.
        K: ``(3, 3)`` intrinsics of ``gt_depth``.
        gt_depth: ``(H, W)`` or ``(1, H, W)`` ground-truth z-depth, 0 = unknown.

    Returns:
        ``{"num_points": int, "l1_inv": float, "sc_inv": float, "l1_rel": float}`` (NaN metrics without points
        that fall on valid ground truth).

    Raises:
        ValueError: wrong shapes.
    """
    pts = torch.as_tensor(points_src, dtype=torch.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_src: expected shape (M, 3), got {tuple(pts.shape)}")
    gt = torch.as_tensor(gt_depth, dtype=torch.float64)
    if gt.ndim == 3 and gt.shape[0] == 1:
        gt = gt[0]
    if gt.ndim != 2:
        raise ValueError(f"gt_depth: expected shape (H, W) or (1, H, W), got {tuple(gt.shape)}")
    Kd = check_intrinsics_3x3(K, "K")
    H, W = gt.shape
    front = pts[:, 2] > 1e-9
    pts = pts[front]
    nan = {"num_points": 0, "l1_inv": float("nan"), "sc_inv": float("nan"), "l1_rel": float("nan")}
    if len(pts) == 0:
        return nan
    uv = fmgeo.project_points(pts[None], Kd[None])[0].round().long()
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    uv, z = uv[inside], pts[inside, 2]
    g = gt[uv[:, 1], uv[:, 0]]
    ok = g > 0
    if int(ok.sum()) == 0:
        return nan
    m = fmgeo.depth_metrics(z[ok].reshape(1, 1, 1, -1), g[ok].reshape(1, 1, 1, -1))
    return {"num_points": int(ok.sum()), **{k: float(m[k].reshape(-1)[0]) for k in ("l1_inv", "sc_inv", "l1_rel")}}


def _to_uint8(img: torch.Tensor) -> np.ndarray:
    return (img.permute(1, 2, 0).clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)


def _pose_matrix(image) -> np.ndarray:
    cfw = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    T = np.eye(4)
    T[:3, :] = np.asarray(cfw.matrix())
    return T


class ColmapMethod:
    """COLMAP's incremental SfM on the source and its targets, with the known pinhole K fixed.

    Call: ``method(source (3, H, W), targets (N, 3, H, W), K (3, 3), gt_depth=None) -> dict`` with ``R (N, 3, 3)``,
    ``t (N, 3)`` (the first target's translation has unit length; the others share its scale), ``depth (H, W)``
    (plane sweep + SGM with COLMAP's poses, in the same units, 0 = invalid), ``failed`` (mapping failed or some
    image was not registered; unregistered targets get ``R = I``, ``t = 0``), ``info`` (registered images, sparse
    points, timings, and ``sparse_depth`` metrics when ``gt_depth (H, W)`` is given) and ``sparse_points``
    ``(M, 3)`` (COLMAP's points seen by the source, in its camera frame and the same units). Tensors are float32.

    Args:
        config: COLMAP and dense-depth options.
    """

    name = "colmap"

    def __init__(self, config: ColmapConfig | None = None):
        self.config = config or ColmapConfig()

    def _reconstruct(self, images: list[np.ndarray], K: torch.Tensor, tmp: Path):
        pycolmap = _pycolmap()
        cfg = self.config
        img_dir = tmp / "images"
        img_dir.mkdir()
        names = [f"view_{i:03d}.png" for i in range(len(images))]
        for name, im in zip(names, images):
            cv2.imwrite(str(img_dir / name), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        db = tmp / "database.db"
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{fx},{fy},{cx},{cy}"
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.use_gpu = False
        extraction.num_threads = cfg.num_threads
        extraction.sift.max_num_features = cfg.max_num_features
        pycolmap.extract_features(db, img_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
        matching = pycolmap.FeatureMatchingOptions()
        matching.use_gpu = False
        matching.num_threads = cfg.num_threads
        pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.multiple_models = False
        opts.min_model_size = 2
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        opts.num_threads = cfg.num_threads
        opts.random_seed = cfg.seed
        opts.extract_colors = False
        opts.mapper.init_min_num_inliers = cfg.init_min_num_inliers
        opts.mapper.init_min_tri_angle = cfg.init_min_tri_angle
        opts.mapper.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
        opts.mapper.abs_pose_refine_focal_length = False
        opts.mapper.abs_pose_refine_extra_params = False
        opts.triangulation.ignore_two_view_tracks = False  # with one target every track is a two-view track
        out = tmp / "sparse"
        out.mkdir()
        recs = pycolmap.incremental_mapping(db, img_dir, out, options=opts)
        return names, recs

    def __call__(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                 gt_depth: torch.Tensor | None = None) -> dict:
        """Run COLMAP on one sample (see the class docstring)."""
        src, tgts, Kd = _check_inputs(source, targets, K)
        cfg = self.config
        n, (H, W) = tgts.shape[0], src.shape[1:]
        R = torch.eye(3).repeat(n, 1, 1)
        t = torch.zeros(n, 3)
        depth = torch.zeros(H, W)
        info: dict = {}
        result = {"R": R, "t": t, "depth": depth, "failed": True, "info": info,
                  "sparse_points": torch.zeros(0, 3)}
        t0 = time.perf_counter()
        images = [_to_uint8(src)] + [_to_uint8(x) for x in tgts]
        pycolmap = _pycolmap()
        old_level = pycolmap.logging.minloglevel
        if cfg.quiet:
            pycolmap.logging.minloglevel = 2  # COLMAP's INFO/WARNING lines would flood the evaluation's output
        try:
            with tempfile.TemporaryDirectory(prefix="fmd_colmap_") as tmp:
                names, recs = self._reconstruct(images, Kd, Path(tmp))
                rec = None
                if recs:
                    with_src = [r for r in recs.values() if r.find_image_with_name(names[0]) is not None]
                    if with_src:
                        rec = max(with_src, key=lambda r: r.num_reg_images())
                if rec is None:
                    info.update(failure="COLMAP registered no model containing the source", registered=[])
                    info["time_pose_s"] = time.perf_counter() - t0
                    return result
                img_src = rec.find_image_with_name(names[0])
                T_src = _pose_matrix(img_src)
                registered = [rec.find_image_with_name(nm) is not None for nm in names[1:]]
                for i, nm in enumerate(names[1:]):
                    if registered[i]:
                        T = _pose_matrix(rec.find_image_with_name(nm)) @ np.linalg.inv(T_src)
                        R[i] = torch.from_numpy(T[:3, :3]).float()
                        t[i] = torch.from_numpy(T[:3, 3]).float()
                ids = [p.point3D_id for p in img_src.points2D if p.has_point3D()]
                xyz = np.array([rec.points3D[k].xyz for k in ids]).reshape(-1, 3)
                pts = xyz @ T_src[:3, :3].T + T_src[:3, 3]
                info.update(registered=registered, num_reg_images=int(rec.num_reg_images()),
                            num_points3d=int(rec.num_points3D()),
                            mean_reproj_error=float(rec.compute_mean_reprojection_error()))
        except (RuntimeError, ValueError) as e:
            info.update(failure=f"COLMAP failed: {e}")
            info["time_pose_s"] = time.perf_counter() - t0
            return result
        finally:
            pycolmap.logging.minloglevel = old_level
        if not registered[0] or float(t[0].norm()) < 1e-12:
            info.update(failure="the first target was not registered (or has zero baseline)")
            info["time_pose_s"] = time.perf_counter() - t0
            return result
        scale = 1.0 / float(t[0].norm())
        t *= scale
        pts = torch.from_numpy(pts * scale).float()
        info.update(scale=scale, num_sparse_points=int(len(pts)), time_pose_s=time.perf_counter() - t0)
        result["sparse_points"] = pts
        if gt_depth is not None:
            info["sparse_depth"] = sparse_depth_accuracy(pts, Kd, gt_depth)
        if cfg.depth:
            t1 = time.perf_counter()
            z = pts[:, 2][pts[:, 2] > 0]
            near = far = None
            if len(z) >= 8:
                lo, hi = np.percentile(z.numpy(), cfg.depth_percentiles)
                near, far = float(lo) / cfg.depth_margin, float(hi) * cfg.depth_margin
            idx = torch.tensor([i for i in range(n) if registered[i]])
            result["depth"] = plane_sweep_sgm(src, tgts[idx], Kd, R[idx].double(), t[idx].double(),
                                              min_depth=near, max_depth=far, config=cfg.sweep)
            info.update(depth_range=(near, far), time_depth_s=time.perf_counter() - t1,
                        depth_targets=idx.tolist())
        result["failed"] = not all(registered)
        if result["failed"]:
            info["failure"] = f"targets not registered: {[i for i, r in enumerate(registered) if not r]}"
        return result
