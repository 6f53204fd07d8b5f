"""Does the bundle adjustment's objective hold the ground truth, and is the camera what the intrinsics say?

On a reconstruction kept by ``bench/reconstruct_sequences.py --out R`` (its keyframes and chained trajectory),
this rebuilds the SIFT tracks as ``fmd reconstruct`` does, triangulates them (1 deg smallest angle, 20 px) and
adjusts with pycolmap (twice, the points still off by 3 px dropped in between, as ``bundle_adjust`` does), printing the mean reprojection error and the ATE RMSE (Sim(3)) for:

- the ground-truth poses (moved onto the chain by a Sim(3)) held fixed, only the points adjusted;
- the full adjustment started from the chained poses and from the ground-truth ones (intrinsics fixed, as
  ``fmnet.reconstruct.bundle_adjust`` does);
- the same from the chain with the focal lengths free, and with the focal lengths and the principal point free;
- with ``--alt-K fx,fy,cx,cy``: the fixed-intrinsics adjustment with that camera instead.

If the adjustment from the ground truth ends where the one from the chain does, the objective (tracks + camera),
not the start, decides the trajectory.

Usage::

    python bench/reconstruct_sequences.py --sequences kitti --no-colmap --out R
    python bench/ba_intrinsics.py --sequence kitti --out R [--alt-K 707.0912,707.0912,601.8873,183.1104]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import sys
from pathlib import Path

import numpy as np


def _bench():
    spec = importlib.util.spec_from_file_location("reconstruct_sequences",
                                                  Path(__file__).with_name("reconstruct_sequences.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequence", required=True)
    p.add_argument("--out", required=True, help="the --out folder of bench/reconstruct_sequences.py")
    p.add_argument("--alt-K", default=None, help="another camera to try: fx,fy,cx,cy")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    import pycolmap

    from baselines.classic import SiftConfig, sift_features
    from fmnet.io import read_image
    from fmnet.reconstruct import KeyframeConfig, TrackBuilder, associate_timestamps, read_trajectory, umeyama_alignment
    from fmnet.reconstruct import refine

    rs = _bench()
    key, out = args.sequence, Path(args.out) / args.sequence
    gt = rs.ground_truth(key)
    summary = json.loads((out / "summary.json").read_text())
    K0, (W, H), kfs = np.array(summary["K"]), summary["image_size"], summary["keyframes"]
    ts, chained = read_trajectory(out / "trajectory_chained.txt")
    ei, gi = associate_timestamps(ts, gt[0], 0.02)
    G = gt[1][gi]
    s, R, t = umeyama_alignment(G[:, :3, 3], chained[:, :3, 3])
    G_on_chain = G.copy()
    G_on_chain[:, :3, :3] = R @ G[:, :3, :3]
    G_on_chain[:, :3, 3] = s * G[:, :3, 3] @ R.T + t
    tb = TrackBuilder(K0, window=summary["options"].get("window", 6))
    max_features = summary["options"]["keyframes"].get("max_features", KeyframeConfig().max_features)
    for k in kfs:
        img = np.clip(read_image(rs.REAL / rs.SEQUENCES[key]["folder"] / k["name"]) * 255 + 0.5, 0, 255).astype(np.uint8)
        f = sift_features(img, SiftConfig(max_features=max_features))
        tb.add(f.keypoints, f.descriptors, img)
    tracks, names, n = tb.tracks(), [k["name"] for k in kfs], len(kfs)

    def build(K, c2w):
        w2c, cen = np.linalg.inv(c2w), c2w[:, :3, 3]
        P = K @ w2c[:, :3, :4]
        good, pts = [], []
        for tr in tracks:
            kf, kp = tr[:, 0], tr[:, 1]
            uv = np.stack([tb.keypoints[a][b] for a, b in zip(kf, kp)])
            X = refine.triangulate_track(P[kf], uv)
            if not np.isfinite(X).all():
                continue
            Xc = np.einsum("lij,j->li", w2c[kf, :3, :3], X) + w2c[kf, :3, 3]
            if (Xc[:, 2] <= 0).any():
                continue
            pr = Xc @ K.T
            if np.linalg.norm(pr[:, :2] / pr[:, 2:] - uv, axis=1).max() > 20:
                continue
            r = X - cen[kf]
            r /= np.linalg.norm(r, axis=1, keepdims=True)
            if (r @ r.T).min() > np.cos(np.radians(1.0)):
                continue
            good.append(tr)
            pts.append(X)
        rec, _ = refine._build(K, (W, H), names, c2w, tb.keypoints, good, np.array(pts),
                               np.full((len(good), 3), 200, np.uint8))
        return rec

    def adjust(rec, poses=True, focal=False, pp=False):
        o = pycolmap.BundleAdjustmentOptions()
        o.refine_focal_length, o.refine_principal_point, o.refine_extra_params = focal, pp, False
        o.refine_rig_from_world, o.print_summary = poses, False
        o.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        o.ceres.loss_function_scale = 1.0
        o.ceres.solver_options.max_num_iterations = 200
        c = pycolmap.BundleAdjustmentConfig()
        for i in range(1, n + 1):
            if rec.image(i).num_points3D > 0:
                c.add_image(i)
        if not (focal or pp):
            c.set_constant_cam_intrinsics(1)
        c.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        pycolmap.create_default_bundle_adjuster(o, c, rec).solve()
        rec.update_point_3d_errors()
        for pid in list(rec.point3D_ids()):  # as bundle_adjust: drop what is still off by 3 px, adjust again
            if rec.point3D(pid).error > 3.0:
                rec.delete_point3D(pid)
        pycolmap.create_default_bundle_adjuster(o, c, rec).solve()
        rec.update_point_3d_errors()
        return rec

    def row(label, rec):
        cam = np.array(rec.camera(1).params) - [0, 0, 0.5, 0.5]
        ate = rs._ate(ts, refine._poses(rec, n, chained), gt)["ate_rmse"]
        print(f"| {label} | {rec.num_points3D()} | {rec.compute_mean_reprojection_error():.3f} | {ate:.4f} | "
              f"{', '.join(f'{v:.1f}' for v in cam)} |", flush=True)

    print(f"{key}: {n} keyframes, {len(tracks)} tracks\n")
    print("| adjustment | points | reprojection error (px) | ATE RMSE | fx, fy, cx, cy |")
    print("|---|---|---|---|---|")
    row("ground-truth poses fixed, points only", adjust(build(K0, G_on_chain), poses=False))
    row("from the chain (intrinsics fixed: reconstruct's)", adjust(build(K0, chained)))
    row("from the ground truth (intrinsics fixed)", adjust(build(K0, G_on_chain)))
    row("from the chain, focal lengths free", adjust(build(K0, chained), focal=True))
    row("from the chain, focal lengths and principal point free", adjust(build(K0, chained), focal=True, pp=True))
    if args.alt_K:
        fx, fy, cx, cy = (float(v) for v in args.alt_K.split(","))
        K1 = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        row(f"from the chain, intrinsics fixed at {args.alt_K}", adjust(build(K1, chained)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
