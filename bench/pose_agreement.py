"""Benchmark: can the images themselves check a pose? SIFT consensus matches against the network's and the true pose.

For each pair, the classic pipeline's SIFT matches and fundamental-matrix RANSAC consensus are computed at the
network size (``baselines.classic.translation_observability``'s first half); the share of those consensus matches
whose Sampson distance to the epipolar geometry of a pose is at most 1 / 2 / 4 px is reported for the network's own
pose (``FMD.predict``) and for the true pose, beside the network's rotation and translation errors. If the true pose
explained the matches clearly better than a wrong network pose, the share would flag unreliable network poses;
where both explain them alike, the matches at that size do not determine the translation direction.

Command (one thread)::

    python bench/pose_agreement.py --weights fmnet/weights/fmd_default.pt --pairs 10
"""

from __future__ import annotations

import argparse
import statistics

import torch

import fmgeo
import fmnet
from baselines.classic import PoseConfig
from baselines.classic.pose import _consensus
from fmnet.data import make_dataset

SETS = [("7scenes", "../shared/data/real/7scenes_redkitchen", {"gap": 2, "stride": 10}, (192, 160)),
        ("kitti", "../shared/data/real/kitti_odometry_stretch", {"gap": 2, "stride": 4}, (320, 96)),
        ("tum", "../shared/data/real/tum_fr1_xyz_pairs", {}, (192, 160)),
        ("heldout", None, {"preset": "heldout", "seed": 2000, "length": 16}, (192, 160))]
THRESHOLDS = (1.0, 2.0, 4.0)


def _shares(p_src: torch.Tensor, p_tgt: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> list:
    F = fmgeo.fundamental_from_pose(K[None], K[None], R[None].double(), t[None].double())
    d = fmgeo.sampson_distance(p_src[None], p_tgt[None], F)[0].sqrt()
    return [float((d <= th).double().mean()) for th in THRESHOLDS]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped weights)")
    ap.add_argument("--pairs", type=int, default=10, help="pairs per set (the first ones)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    net = fmnet.load(args.weights)
    config = PoseConfig()
    print("| set | size | pairs with a consensus | consensus matches (median) | share within 1 / 2 / 4 px, network "
          "pose (median) | same, true pose | network rot / trans error (deg, median) |")
    print("|---|---|---|---|---|---|---|")
    for name, path, options, size in SETS:
        ds = make_dataset("synthetic" if path is None else name, path, num_views=2, size=size, **options)
        rows = []
        for i in range(min(len(ds), args.pairs)):
            s = ds[i]
            x, y, K = s["source"], s["targets"], s["K"].float()
            try:
                Kd, p_src, p_tgt, _, rs, info = _consensus(x, y[0], K.double(), config)
            except Exception:  # too few matches or inliers: nothing to check against
                continue
            ps, pt = p_src[rs.inliers].double(), p_tgt[rs.inliers].double()
            r = net.predict(x[None], y[None], K[None])
            T = s["T_tgt_src"][0].double()
            rows.append((info["num_inliers"], _shares(ps, pt, Kd, r.R[0, 0], r.t[0, 0]),
                         _shares(ps, pt, Kd, T[:3, :3], T[:3, 3]),
                         float(fmgeo.rotation_error_deg(r.R[0, :1].double(), T[None, :3, :3])),
                         float(fmgeo.translation_error_deg(r.t[0, :1].double(), T[None, :3, 3]))))
        if not rows:
            print(f"| {name} | {size[0]}x{size[1]} | 0 | - | - | - | - |")
            continue

        def med(values):
            return statistics.median(values)

        net_s = " / ".join(f"{med([r[1][k] for r in rows]):.2f}" for k in range(len(THRESHOLDS)))
        gt_s = " / ".join(f"{med([r[2][k] for r in rows]):.2f}" for k in range(len(THRESHOLDS)))
        print(f"| {name} | {size[0]}x{size[1]} | {len(rows)} | {med([r[0] for r in rows]):.0f} | {net_s} | {gt_s} | "
              f"{med([r[3] for r in rows]):.1f} / {med([r[4] for r in rows]):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
