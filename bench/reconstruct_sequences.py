"""ATE RMSE, time per frame and fused-cloud accuracy of ``fmd reconstruct`` on the shared real sequences, beside
COLMAP's incremental mapping (pycolmap) on the same frames with the same intrinsics.

    python bench/reconstruct_sequences.py --sequences 7scenes kitti tum --frames 30 --json bench_reconstruct.json

For each sequence: ``fmnet.reconstruct.reconstruct`` (the default pair poses, the bundle adjustment), its chained
trajectory before the adjustment, and COLMAP (``extract_features`` / ``match_exhaustive`` /
``incremental_mapping`` in a temporary folder, the pinhole camera fixed). ATE after a Sim(3) alignment on the
frames each method has, and on the frames both have. 7-Scenes also gets the median distance of ``fused.ply``'s
points (Sim(3)-aligned with the trajectory's alignment) to the ground-truth depth's points of the keyframes.
Times are wall-clock on this machine; the load average at the start and end is printed beside them.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

REAL = Path(os.environ.get("FMD_REAL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "real"))
if not REAL.is_dir():
    REAL = Path("/work/shared/data/real")

SEQUENCES = {
    "7scenes": {"folder": "7scenes_redkitchen", "glob": "*.color.jpg", "K": (585.0, 585.0, 320.0, 240.0)},
    "kitti": {"folder": "kitti_odometry_stretch/image_l", "glob": None, "gt": "kitti_odometry_stretch",
              "K": (718.856, 718.856, 607.1928, 185.2157)},
    "tum": {"folder": "tum_fr1_rpy_window/rgb", "glob": None, "gt": "tum_fr1_rpy_window",
            "K": (517.3, 516.5, 318.6, 255.3)},
}


def colmap_trajectory(paths: list[Path], K: tuple, threads: int = 2, forward: bool = False
                      ) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """COLMAP incremental mapping of ``paths``: ``(frame indices, cam2world, seconds, info)`` of its largest model.

    ``forward``: also accept an initial pair that moves along the optical axis (COLMAP's
    ``init_max_forward_motion`` 0.95 -> 1.0: a driving sequence has no other pairs). Without a model the mapping is
    retried once with it.
    """
    import pycolmap

    from baselines.colmap import ColmapConfig

    folder = paths[0].parent
    names = [p.name for p in paths]
    t0 = time.perf_counter()
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        with tempfile.TemporaryDirectory(prefix="fmd_bench_colmap_") as tmp:
            db = Path(tmp) / "database.db"
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = "PINHOLE"
            reader.camera_params = f"{K[0]},{K[1]},{K[2] + 0.5},{K[3] + 0.5}"
            ext = pycolmap.FeatureExtractionOptions()
            ext.use_gpu = False
            ext.num_threads = threads
            pycolmap.extract_features(db, folder, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
            match = pycolmap.FeatureMatchingOptions()
            match.use_gpu = False
            match.num_threads = threads
            pycolmap.match_exhaustive(db, matching_options=match, device=pycolmap.Device.cpu)
            opts = pycolmap.IncrementalPipelineOptions()
            opts.multiple_models = False
            opts.ba_refine_focal_length = False
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
            opts.num_threads = threads
            opts.extract_colors = False
            # the project's COLMAP settings (baselines/colmap.py ColmapConfig): COLMAP's own initial-pair limits
            # (100 inliers, 16 deg) start no model on the short driving stretch
            cfg = ColmapConfig()
            opts.mapper.init_min_num_inliers = cfg.init_min_num_inliers
            opts.mapper.init_min_tri_angle = cfg.init_min_tri_angle
            opts.mapper.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
            opts.random_seed = cfg.seed
            opts.min_model_size = 3  # COLMAP's 10 discards every model of a short stretch
            if forward:
                opts.mapper.init_max_forward_motion = 1.0
            out = Path(tmp) / "sparse"
            out.mkdir()
            recs = pycolmap.incremental_mapping(db, folder, out, options=opts)
    finally:
        pycolmap.logging.minloglevel = old
    seconds = time.perf_counter() - t0
    if not recs and not forward:
        idx, poses, more, info = colmap_trajectory(paths, K, threads, forward=True)
        return idx, poses, seconds + more, info
    if not recs:
        return np.zeros(0, int), np.zeros((0, 4, 4)), seconds, {"registered": 0, "forward": forward}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    idx, poses = [], []
    for img in rec.images.values():
        if not img.has_pose:
            continue
        M = np.eye(4)
        M[:3, :4] = img.cam_from_world().matrix()
        idx.append(names.index(img.name))
        poses.append(np.linalg.inv(M))
    order = np.argsort(idx)
    info = {"registered": len(idx), "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
            "points": int(rec.num_points3D()), "forward": forward}
    return np.array(idx)[order], np.array(poses)[order], seconds, info


def _ate(stamps, c2w, gt, subset=None) -> dict | None:
    from fmnet.reconstruct import evaluate_trajectory

    stamps, c2w = np.asarray(stamps, float), np.asarray(c2w)
    if subset is not None:
        keep = np.isin(stamps, subset)
        stamps, c2w = stamps[keep], c2w[keep]
    if len(stamps) < 3:
        return None
    try:
        return evaluate_trajectory((stamps, c2w), gt, max_dt=0.02).to_dict()
    except ValueError as exc:
        return {"error": str(exc)}


def fused_accuracy(out: Path, result, gt, folder: Path) -> dict:
    """Median distance of the fused points (aligned to the ground truth) to the GT depth points of the keyframes."""
    from scipy.spatial import cKDTree

    from fmnet.data.readers import read_depth_png
    from fmnet.reconstruct import associate_timestamps, umeyama_alignment

    ts_g, T_g = gt
    ei, gi = associate_timestamps(np.array(result.timestamps), ts_g, 0.02)
    s, R, t = umeyama_alignment(result.cam2world[ei, :3, 3], T_g[gi, :3, 3])
    P = result.points.astype(np.float64) @ (s * R).T + t
    Kd = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    gt_pts = []
    for e, g in zip(ei, gi):
        stem = Path(result.names[e]).name.split(".color")[0]
        d = read_depth_png(str(folder / f"{stem}.depth.png"), 1000.0, (0, 65535))
        v, u = np.mgrid[0:d.shape[0]:4, 0:d.shape[1]:4]
        z = d[v, u]
        ok = z > 0
        X = np.stack([u[ok], v[ok], np.ones(ok.sum())], 1) @ np.linalg.inv(Kd).T * z[ok][:, None]
        gt_pts.append(X @ T_g[g, :3, :3].T + T_g[g, :3, 3])
    tree = cKDTree(np.concatenate(gt_pts))
    dist, _ = tree.query(P, k=1)
    return {"median_m": float(np.median(dist)), "p90_m": float(np.percentile(dist, 90)), "points": int(len(P))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", nargs="+", default=list(SEQUENCES), choices=list(SEQUENCES))
    ap.add_argument("--frames", type=int, default=None, help="use only the first N frames of each sequence")
    ap.add_argument("--poses", default=None, help="pair poses (default: fmnet.reconstruct.DEFAULT_POSES)")
    ap.add_argument("--size", default=None, help="network size WxH (default: the pipeline's)")
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--colmap-only", action="store_true",
                    help="run COLMAP only, against the reconstructions kept under --out by an earlier run")
    ap.add_argument("--out", default=None, help="keep the reconstructions under this folder")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from fmnet.io import list_images
    from fmnet.reconstruct import DEFAULT_POSES, ReconstructOptions, read_ground_truth, reconstruct

    report = {"load_start": os.getloadavg()[0], "cpus": os.cpu_count()}
    for key in args.sequences:
        spec = SEQUENCES[key]
        folder = REAL / spec["folder"]
        paths = list_images(folder, spec["glob"])[: args.frames]
        gt = read_ground_truth(REAL / spec.get("gt", spec["folder"]))
        opts = ReconstructOptions(intrinsics=spec["K"], poses=args.poses or DEFAULT_POSES, size=args.size)
        out = Path(args.out) / key if args.out else Path(tempfile.mkdtemp(prefix=f"fmd_bench_{key}_"))
        if args.colmap_only:
            from fmnet.reconstruct import read_trajectory

            stamps_ours, T_ours = read_trajectory(out / "trajectory.txt")
            idx, c2w, csecs, info = colmap_trajectory(paths, spec["K"])
            from fmnet.reconstruct import frame_timestamp

            stamps = [frame_timestamp(paths[i].name, int(i)) for i in idx]
            entry = {"colmap": {**info, "seconds": csecs, "per_frame_s": csecs / len(paths),
                                "ate_all": _ate(stamps, c2w, gt),
                                "ate_on_our_keyframes": _ate(stamps, c2w, gt, subset=stamps_ours)},
                     "ate_ours_on_colmap_frames": _ate(stamps_ours, T_ours, gt, subset=stamps)}
            report[key] = entry
            print(json.dumps({key: entry}, indent=1, default=float), flush=True)
            continue
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        r = reconstruct(paths, out=out, options=opts)
        secs = time.perf_counter() - t0
        entry = {"frames": len(paths), "keyframes": len(r.names), "seconds": secs, "per_frame_s": secs / len(paths),
                 "load": [load0, os.getloadavg()[0]], "poses_used": r.summary["poses_used"],
                 "mean_reprojection_error_px": r.mean_reprojection_error,
                 "skipped": {f["name"]: f["reason"] for f in r.frames if f["status"] == "skipped"},
                 "ate_refined": _ate(r.timestamps, r.cam2world, gt),
                 "ate_chained": _ate(r.timestamps, r.cam2world_chained, gt),
                 "fused_points": int(len(r.points))}
        if key == "7scenes" and len(r.points):
            entry["fused_accuracy"] = fused_accuracy(out, r, gt, folder)
        if not args.no_colmap:
            from fmnet.reconstruct import frame_timestamp

            load0 = os.getloadavg()[0]
            idx, c2w, csecs, info = colmap_trajectory(paths, spec["K"])
            stamps = [frame_timestamp(paths[i].name, int(i)) for i in idx]
            entry["colmap"] = {**info, "seconds": csecs, "per_frame_s": csecs / len(paths),
                               "load": [load0, os.getloadavg()[0]], "ate_all": _ate(stamps, c2w, gt),
                               "ate_on_our_keyframes": _ate(stamps, c2w, gt, subset=r.timestamps)}
            entry["ate_refined_on_colmap_frames"] = _ate(r.timestamps, r.cam2world, gt, subset=stamps)
        report[key] = entry
        print(json.dumps({key: entry}, indent=1, default=float), flush=True)
    report["load_end"] = os.getloadavg()[0]
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
