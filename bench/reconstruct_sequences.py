"""ATE RMSE, time per frame and fused-cloud accuracy of ``fmd reconstruct`` on the shared real sequences, beside
COLMAP's incremental mapping (pycolmap) on the same frames with the same intrinsics.

    python bench/reconstruct_sequences.py --sequences 7scenes kitti tum --frames 30 --json bench_reconstruct.json

For each sequence: ``fmnet.reconstruct.reconstruct`` (the default pair poses, the bundle adjustment), its chained
trajectory before the adjustment, and COLMAP (``extract_features`` / ``match_exhaustive`` /
``incremental_mapping`` in a temporary folder, the pinhole camera fixed). ATE after a Sim(3) alignment on the
frames each method has, and on the frames both have. The sequences with ground-truth depth (7-Scenes, HoloLens)
also get the distance of ``fused.ply``'s points to the ground-truth depth's points of the keyframes (median, 90th
percentile, nearest neighbour), the cloud moved by a Sim(3) alignment of the keyframe poses (rotation from the
cameras' orientations, scale and translation from their centres: a centre-only alignment leaves the roll about a
straight path free, 8 degrees on the 7-Scenes frames), beside the same for the network's depth fused with the same
filter (``--fuse-depth network``, from the kept keyframe depth) and for the bundle adjustment's sparse points.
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
    "hololens": {"folder": "hololens_dvmvs/images", "glob": None, "gt": "hololens_dvmvs/poses.txt",
                 "K": (495.568, 495.482, 269.503, 169.194)},
}


def ground_truth(key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(timestamps, cam2world)`` of a sequence; HoloLens: ``poses.txt`` (a 4x4 a line, the images in order),
    timestamps = the image numbers."""
    from fmnet.io import list_images
    from fmnet.reconstruct import frame_timestamp, read_ground_truth

    spec = SEQUENCES[key]
    if key != "hololens":
        return read_ground_truth(REAL / spec.get("gt", spec["folder"]))
    poses = np.loadtxt(REAL / spec["gt"]).reshape(-1, 4, 4)
    names = list_images(REAL / spec["folder"])
    return np.array([frame_timestamp(p.name, i) for i, p in enumerate(names)], float), poses


def gt_depth(key: str, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The ground-truth depth (metres) of a frame and its intrinsics, or None for a sequence without."""
    from fmnet.data.readers import read_depth_png

    if key == "7scenes":
        stem = Path(name).name.split(".color")[0]
        d = read_depth_png(str(REAL / SEQUENCES[key]["folder"] / f"{stem}.depth.png"), 1000.0, (0, 65535))
        return d, np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    if key == "hololens":
        d = read_depth_png(str(REAL / "hololens_dvmvs" / "depth" / name), 1000.0, (0,))
        fx, fy, cx, cy = SEQUENCES[key]["K"]
        return d, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    return None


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


def pose_alignment(est: np.ndarray, gt: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Sim(3) ``(s, R, t)`` taking ``est`` camera-to-world poses onto ``gt`` (both ``(N, 4, 4)``): ``R`` the chordal
    mean of ``R_gt R_est^T``, then ``s``, ``t`` by least squares on the centres."""
    M = sum(g[:3, :3] @ e[:3, :3].T for e, g in zip(est, gt))
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    ce, cg = est[:, :3, 3] @ R.T, gt[:, :3, 3]
    a, b = ce - ce.mean(0), cg - cg.mean(0)
    s = float((a * b).sum() / max((a * a).sum(), 1e-300))
    return s, R, cg.mean(0) - s * ce.mean(0)


def fused_accuracy(key: str, out: Path, result, gt) -> dict:
    """Distance of the fused points, of the network's depth fused the same way and of the sparse points (aligned
    to the ground truth) to the GT depth points of the keyframes."""
    import pycolmap
    from scipy.spatial import cKDTree

    from fmnet.reconstruct import associate_timestamps, fuse_depth_maps, umeyama_alignment

    ts_g, T_g = gt
    ei, gi = associate_timestamps(np.array(result.timestamps), ts_g, 0.02)
    gt_pts = []
    for e, g in zip(ei, gi):
        d, Kd = gt_depth(key, result.names[e])
        v, u = np.mgrid[0:d.shape[0]:4, 0:d.shape[1]:4]
        z = d[v, u]
        ok = z > 0
        X = np.stack([u[ok], v[ok], np.ones(ok.sum())], 1) @ np.linalg.inv(Kd).T * z[ok][:, None]
        gt_pts.append(X @ T_g[g, :3, :3].T + T_g[g, :3, 3])
    tree = cKDTree(np.concatenate(gt_pts))
    poses = pose_alignment(result.cam2world[ei], T_g[gi])
    centres = umeyama_alignment(result.cam2world[ei, :3, 3], T_g[gi, :3, 3])

    def dist(points: np.ndarray, sim) -> dict:
        if not len(points):
            return {"points": 0}
        s, R, t = sim
        d, _ = tree.query(np.asarray(points, np.float64) @ (s * R).T + t, k=1)
        return {"median_m": float(np.median(d)), "p90_m": float(np.percentile(d, 90)), "points": int(len(points))}

    summary = json.loads((out / "summary.json").read_text())
    report = {"fused": dist(result.points, poses), "fused_centre_alignment": dist(result.points, centres),
              "fuse_depth": result.summary["options"]["fuse_depth"]}
    kfs = summary["keyframes"]
    H, W = summary["image_size"][1], summary["image_size"][0]
    cfg = result.summary["fusion"]["config"] if result.summary.get("fusion") else None
    with_depth = [i for i, k in enumerate(kfs) if k["folder"] and (out / k["folder"] / "depth.npy").is_file()]
    if cfg is not None and len(with_depth) >= 2 and report["fuse_depth"] != "network":
        from fmnet.reconstruct import FusionConfig

        def load(j: int):
            k = kfs[with_depth[j]]
            return np.load(out / k["folder"] / "depth.npy").reshape(H, W) * k["depth_scale"], None

        P, _, _ = fuse_depth_maps(load, np.array(summary["K"]), result.cam2world[with_depth], FusionConfig(**cfg))
        report["network_depth_fused"] = dist(P, poses)
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    report["sparse"] = dist(np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3), poses)
    return report


def fuse_again(key: str, out: Path, gt, options) -> dict:
    """The sweep and the fusion of ``options`` run again on a reconstruction kept in ``out`` (its trajectory, its
    keyframes' network depth), scored like :func:`fused_accuracy` (the pairs and the adjustment are not rerun)."""
    from types import SimpleNamespace

    from fmnet.io import read_image
    from fmnet.reconstruct import fuse_depth_maps, read_trajectory, sweep_keyframes

    summary = json.loads((out / "summary.json").read_text())
    kfs = [k for k in summary["keyframes"] if k["folder"] and (out / k["folder"] / "depth.npy").is_file()]
    ts, c2w = read_trajectory(out / "trajectory.txt")
    keep = [i for i, k in enumerate(summary["keyframes"]) if k in kfs]
    K = np.array(summary["K"])
    W, H = summary["image_size"]
    folder = REAL / SEQUENCES[key]["folder"]

    def prior(i: int) -> np.ndarray:
        return np.load(out / kfs[i]["folder"] / "depth.npy").reshape(H, W) * kfs[i]["depth_scale"]

    def image(i: int) -> np.ndarray:
        return np.clip(read_image(folder / kfs[i]["name"]) * 255.0 + 0.5, 0, 255).astype(np.uint8)

    t0 = time.perf_counter()
    depths = {}
    if options.fuse_depth == "sweep":
        for i, d, _ in sweep_keyframes(image, prior, K, c2w[keep], options.sweep, progress=True):
            depths[i] = d
    sweep_s = time.perf_counter() - t0
    P, C, _ = fuse_depth_maps(lambda i: (depths[i] if depths.get(i) is not None else prior(i), None), K, c2w[keep],
                              options.fusion)
    result = SimpleNamespace(timestamps=list(ts[keep]), names=[k["name"] for k in kfs], cam2world=c2w[keep],
                             points=P, summary={"options": options.to_dict(),
                                                "fusion": {"config": options.fusion.__dict__}})
    return {**fused_accuracy(key, out, result, gt), "sweep_s": sweep_s, "keyframes": len(kfs)}


def refine_again(key: str, out: Path, gt, window: int, depth_init: bool, init: str = "chained") -> dict:
    """The tracks and the bundle adjustment of the current code run again on a reconstruction kept in ``out``
    (its keyframes, chained trajectory and written depth; the pairs are not rerun): what ``reconstruct`` gives with
    these tracks and this refinement. ``init="gt"`` starts from the ground-truth poses (moved onto the chained
    trajectory by a Sim(3)) instead: what the adjustment's objective holds at its best start."""
    from baselines.classic import SiftConfig, sift_features
    from fmnet.io import read_image
    from fmnet.reconstruct import (KeyframeConfig, TrackBuilder, associate_timestamps, bundle_adjust, read_trajectory,
                                   umeyama_alignment)

    summary = json.loads((out / "summary.json").read_text())
    K, (W, H) = np.array(summary["K"]), summary["image_size"]
    kfs = summary["keyframes"]
    ts, chained = read_trajectory(out / "trajectory_chained.txt")
    if init == "gt":
        ei, gi = associate_timestamps(ts, gt[0], 0.02)
        if len(ei) != len(ts):
            raise ValueError(f"{key}: only {len(ei)} of {len(ts)} keyframes have a ground-truth pose")
        G = gt[1][gi]
        s, R, t = umeyama_alignment(G[:, :3, 3], chained[:, :3, 3])
        chained = G.copy()
        chained[:, :3, :3] = R @ G[:, :3, :3]
        chained[:, :3, 3] = s * G[:, :3, 3] @ R.T + t
    folder = REAL / SEQUENCES[key]["folder"]
    max_features = summary["options"]["keyframes"].get("max_features", KeyframeConfig().max_features)
    t0 = time.perf_counter()
    tb = TrackBuilder(K, window=window)
    depths = []
    for k in kfs:
        img = np.clip(read_image(folder / k["name"]) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        f = sift_features(img, SiftConfig(max_features=max_features))
        tb.add(f.keypoints, f.descriptors, img)
        if k["folder"] and (out / k["folder"] / "depth.npy").is_file():
            D = np.load(out / k["folder"] / "depth.npy").reshape(H, W)
            uv = np.clip(np.round(f.keypoints).astype(np.int64), 0, [W - 1, H - 1]).reshape(-1, 2)
            depths.append(D[uv[:, 1], uv[:, 0]].astype(np.float64))
        else:
            depths.append(None)
    tracks_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ba = bundle_adjust(K, (W, H), [k["name"] for k in kfs], chained, tb.keypoints, tb.tracks(), tb.colors,
                       keypoint_depths=depths if depth_init else None)
    return {"window": window, "depth_init": depth_init, "init": init, "keyframes": len(kfs),
            "ate_start": _ate(ts, chained, gt), "ate_refined": _ate(ts, ba.cam2world, gt), "ok": ba.ok,
            "points": int(len(ba.points)), "mean_reprojection_error_px": ba.mean_reprojection_error,
            "tracks_s": tracks_s, "refine_s": time.perf_counter() - t0}


def pair_scales_again(key: str, out: Path, gt) -> dict:
    """Per keyframe pair of a reconstruction kept in ``out`` (its chained trajectory, its keyframes' pair poses and
    network depth): the pose's errors against the ground truth, and the ratio of its step length to the previous
    pair's three ways: the ground truth's, the kept chain's, and the one the keypoints triangulated by both pairs
    give (:func:`fmnet.reconstruct.two_view_depths`, the tracks' verified matches); also the median ratio of the
    pair's triangulated keypoints to its network depth (1 = the depth agrees with the pair's translation)."""
    from baselines.classic import SiftConfig, match_descriptors, sift_features
    from fmnet.io import read_image
    from fmnet.reconstruct import (KeyframeConfig, TrackBuilder, associate_timestamps, read_trajectory,
                                   scale_from_points, two_view_depths)

    summary = json.loads((out / "summary.json").read_text())
    K, (W, H) = np.array(summary["K"]), summary["image_size"]
    kfs = summary["keyframes"]
    ts, chained = read_trajectory(out / "trajectory_chained.txt")
    ei, gi = associate_timestamps(ts, gt[0], 0.02)
    if len(ei) != len(ts):
        raise ValueError(f"{key}: only {len(ei)} of {len(ts)} keyframes have a ground-truth pose")
    G = gt[1][gi]
    step_gt = np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1)
    step_ch = np.linalg.norm(np.diff(chained[:, :3, 3], axis=0), axis=1)
    folder = REAL / SEQUENCES[key]["folder"]
    max_features = summary["options"]["keyframes"].get("max_features", KeyframeConfig().max_features)
    tb = TrackBuilder(K)

    def features(name: str):
        img = np.clip(read_image(folder / name) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return sift_features(img, SiftConfig(max_features=max_features))

    rows, prev, z_model = [], features(kfs[0]["name"]), None
    for k in range(len(kfs) - 1):
        cur = features(kfs[k + 1]["name"])
        kf_summary = json.loads((out / kfs[k]["folder"] / "summary.json").read_text())
        T = np.loadtxt(out / kfs[k]["folder"] / "poses.txt")
        T[:3, 3] /= np.linalg.norm(T[:3, 3])
        D = np.load(out / kfs[k]["folder"] / "depth.npy").reshape(H, W) / kf_summary.get(
            "chain_depth_scale", kf_summary["chain_scale"])
        T_gt = np.linalg.inv(G[k + 1]) @ G[k]
        dR = T[:3, :3] @ T_gt[:3, :3].T
        t_gt = T_gt[:3, 3] / np.linalg.norm(T_gt[:3, 3])
        m = tb._verified(prev.keypoints, cur.keypoints, match_descriptors(prev.descriptors, cur.descriptors))
        za, zb, ok = two_view_depths(prev.keypoints[m[:, 0]], cur.keypoints[m[:, 1]], K, T)
        uv = np.clip(np.round(prev.keypoints[m[ok, 0]]).astype(np.int64), 0, [W - 1, H - 1]).reshape(-1, 2)
        row = {"keyframe": kfs[k]["name"], "scale_source": kfs[k]["scale_source"],
               "rotation_error_deg": float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))),
               "direction_error_deg": float(np.degrees(np.arccos(np.clip(T[:3, 3] @ t_gt, -1, 1)))),
               "network_depth_vs_triangulated": scale_from_points(za[ok], D[uv[:, 1], uv[:, 0]])[0]}
        if k > 0:
            s_tri, n = (scale_from_points(z_model[m[ok, 0]], za[ok]) if len(m) else (None, 0))
            row.update({"step_ratio_gt": float(step_gt[k] / step_gt[k - 1]),
                        "step_ratio_chained": float(step_ch[k] / step_ch[k - 1]),
                        "step_ratio_triangulated": s_tri, "triangulated_by_both": n})
        rows.append(row)
        z_model = np.full(len(cur.keypoints), np.nan)
        z_model[m[ok, 1]] = zb[ok]
        prev = cur

    def err(name: str) -> np.ndarray:
        return np.array([abs(r[name] / r["step_ratio_gt"] - 1) for r in rows[1:] if r.get(name) is not None])

    return {"pairs": rows, "chained_step_ratio_error": {"max": float(err("step_ratio_chained").max()),
                                                        "median": float(np.median(err("step_ratio_chained")))},
            "triangulated_step_ratio_error": ({"max": float(err("step_ratio_triangulated").max()),
                                               "median": float(np.median(err("step_ratio_triangulated"))),
                                               "pairs": int(len(err("step_ratio_triangulated")))}
                                              if len(err("step_ratio_triangulated")) else None)}


# the stages of a reconstruction as functions of its modules: (file, function) whose cumulative CPU time is the stage's
CPU_STAGES = {
    "keyframe selection (SIFT, matches to the last keyframe)": ("reconstruct/keyframes.py", "add"),
    "tracks (matches with the window, MAGSAC)": ("reconstruct/refine.py", "add"),
    "pairs: the pipeline (poses, network)": ("reconstruct/run.py", "_pair"),
    "pairs: writing the keyframe folders": ("reconstruct/run.py", "_write_keyframe"),
    "bundle adjustment": ("reconstruct/run.py", "refine"),
    "plane sweep": ("reconstruct/run.py", "sweep_depths"),
    "fusion": ("reconstruct/fuse.py", "fuse_depth_maps"),
    "total": ("reconstruct/run.py", "reconstruct"),
    "  (in these) SIFT detection": ("~", "<method 'detectAndCompute' of 'cv2.Feature2D' objects>"),
    "  (in these) descriptor matching": ("classic/features.py", "match_descriptors"),
    "  (in the sweep) box means": ("classic/plane_sweep.py", "_box"),
    "  (in the sweep) SGM": ("classic/sgm.py", "sgm_aggregate"),
}


def cpu_stages(profile) -> dict:
    """CPU seconds per stage (:data:`CPU_STAGES`) of a ``cProfile.Profile(time.process_time)`` of a reconstruction."""
    import pstats

    stats = pstats.Stats(profile).stats
    return {label: float(sum(v[3] for k, v in stats.items() if k[0].endswith(f) and k[2] == fn))
            for label, (f, fn) in CPU_STAGES.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", nargs="+", default=list(SEQUENCES), choices=list(SEQUENCES))
    ap.add_argument("--frames", type=int, default=None, help="use only the first N frames of each sequence")
    ap.add_argument("--poses", default=None, help="pair poses (default: fmnet.reconstruct.DEFAULT_POSES)")
    ap.add_argument("--size", default=None, help="network size WxH (default: the pipeline's)")
    ap.add_argument("--fuse-depth", default=None, help="depth that is fused (default: ReconstructOptions's)")
    ap.add_argument("--precision", default=None, help="the network's precision (default: ReconstructOptions's)")
    ap.add_argument("--keyframe-files", default="all", choices=("all", "depth"),
                    help="what each keyframe's folder holds (ReconstructOptions.keyframe_files)")
    ap.add_argument("--refine-intrinsics", action="store_true",
                    help="the bundle adjustment also refines the focal lengths and principal point")
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--colmap-only", action="store_true",
                    help="run COLMAP only, against the reconstructions kept under --out by an earlier run")
    ap.add_argument("--fuse-only", action="store_true",
                    help="only the sweep and the fusion again, on the reconstructions kept under --out")
    ap.add_argument("--refine-only", action="store_true",
                    help="only the tracks and the bundle adjustment again, on the reconstructions kept under --out")
    ap.add_argument("--pair-scales", action="store_true",
                    help="only the per-pair poses and step-length ratios (ground truth, chained, triangulated) of the "
                         "reconstructions kept under --out")
    ap.add_argument("--window", type=int, default=None, help="the tracks' window (default ReconstructOptions's)")
    ap.add_argument("--no-depth-init", action="store_true", help="with --refine-only: triangulate with the chain")
    ap.add_argument("--refine-init", default="chained", choices=("chained", "gt"),
                    help="with --refine-only: start from the chained poses or from the ground truth's")
    ap.add_argument("--fuse-views", type=int, default=None, help="the fusion's min_consistent (default FusionConfig's)")
    ap.add_argument("--fuse-tol", type=float, default=None, help="the fusion's rel_tol (default FusionConfig's)")
    ap.add_argument("--cpu-stages", action="store_true",
                    help="profile the reconstruction (cProfile, CPU time) and report the CPU seconds per stage; with "
                         "OMP_NUM_THREADS=1 these are the CPU times of one thread")
    ap.add_argument("--out", default=None, help="keep the reconstructions under this folder")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from fmnet.io import list_images
    from fmnet.reconstruct import DEFAULT_POSES, FusionConfig, ReconstructOptions, reconstruct

    report = {"load_start": os.getloadavg()[0], "cpus": os.cpu_count()}
    for key in args.sequences:
        spec = SEQUENCES[key]
        folder = REAL / spec["folder"]
        paths = list_images(folder, spec["glob"])[: args.frames]
        gt = ground_truth(key)
        fusion = FusionConfig()
        fusion = FusionConfig(neighbours=fusion.neighbours, stride=fusion.stride,
                              min_consistent=args.fuse_views or fusion.min_consistent,
                              rel_tol=args.fuse_tol or fusion.rel_tol)
        opts = ReconstructOptions(intrinsics=spec["K"], poses=args.poses or DEFAULT_POSES, size=args.size,
                                  fuse_depth=args.fuse_depth or ReconstructOptions().fuse_depth, fusion=fusion,
                                  window=args.window or ReconstructOptions().window,
                                  precision=args.precision or ReconstructOptions().precision,
                                  refine_intrinsics=args.refine_intrinsics, keyframe_files=args.keyframe_files)
        out = Path(args.out) / key if args.out else Path(tempfile.mkdtemp(prefix=f"fmd_bench_{key}_"))
        if args.refine_only:
            entry = refine_again(key, out, gt, args.window or ReconstructOptions().window, not args.no_depth_init,
                                 args.refine_init)
            report[key] = entry
            print(json.dumps({key: entry}, indent=1, default=float), flush=True)
            continue
        if args.pair_scales:
            entry = pair_scales_again(key, out, gt)
            report[key] = entry
            print(json.dumps({key: entry}, indent=1, default=float), flush=True)
            continue
        if args.fuse_only:
            entry = fuse_again(key, out, gt, opts)
            report[key] = entry
            print(json.dumps({key: entry}, indent=1, default=float), flush=True)
            continue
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
        profile = None
        if args.cpu_stages:
            import cProfile

            profile = cProfile.Profile(time.process_time)
            profile.enable()
        t0 = time.perf_counter()
        r = reconstruct(paths, out=out, options=opts)
        secs = time.perf_counter() - t0
        if profile is not None:
            profile.disable()
        entry = {"frames": len(paths), "keyframes": len(r.names), "seconds": secs, "per_frame_s": secs / len(paths),
                 "load": [load0, os.getloadavg()[0]], "poses_used": r.summary["poses_used"],
                 "mean_reprojection_error_px": r.mean_reprojection_error,
                 "skipped": {f["name"]: f["reason"] for f in r.frames if f["status"] == "skipped"},
                 "ate_refined": _ate(r.timestamps, r.cam2world, gt),
                 "ate_chained": _ate(r.timestamps, r.cam2world_chained, gt),
                 "fused_points": int(len(r.points)),
                 "scale_sources": [k["scale_source"] for k in r.summary["keyframes"]]}
        if profile is not None:
            entry["cpu_stages_s"] = cpu_stages(profile)
        if gt_depth(key, r.names[0]) is not None and len(r.points):
            entry["fused_accuracy"] = fused_accuracy(key, out, r, gt)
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
