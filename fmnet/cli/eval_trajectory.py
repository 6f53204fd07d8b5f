"""``fmd eval-trajectory EST GT``: ATE RMSE after a Sim(3) alignment and the RPE of a TUM trajectory."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["add_parser", "run"]

EXAMPLES = """\
examples:
  fmd eval-trajectory rec/trajectory.txt ../shared/data/real/7scenes_redkitchen
  fmd eval-trajectory rec/trajectory.txt ../shared/data/real/tum_fr1_rpy_window/groundtruth.txt --max-dt 0.02
  fmd eval-trajectory rec/trajectory.txt ../shared/data/real/kitti_odometry_stretch --align se3 --json
"""


def add_parser(subparsers: argparse._SubParsersAction, name: str = "eval-trajectory", help: str = "") -> None:
    """Registers ``fmd eval-trajectory``."""
    p = subparsers.add_parser(name, help=help, epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
                              description="Associate an estimated TUM trajectory with the ground truth by timestamp "
                              "and print the ATE (RMSE, median, max of the camera centres after a Umeyama "
                              "alignment) and the RPE (translation RMSE, mean rotation) between consecutive "
                              "associated poses.")
    p.add_argument("est", type=Path, help="estimated trajectory (TUM: timestamp tx ty tz qx qy qz qw)")
    p.add_argument("gt", type=Path, help="ground truth: a TUM or KITTI poses file, or a 7-Scenes, TUM RGB-D or "
                                         "KITTI odometry folder")
    p.add_argument("--align", choices=("sim3", "se3", "none"), default="sim3",
                   help="alignment before the ATE (default sim3: monocular estimates have no scale)")
    p.add_argument("--max-dt", type=float, default=0.02, help="largest timestamp difference (default 0.02)")
    p.add_argument("--delta", type=int, default=1, help="RPE step in associated poses (default 1)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs ``fmd eval-trajectory``; prints the table (or JSON)."""
    from fmnet.reconstruct import evaluate_trajectory

    e = evaluate_trajectory(args.est, args.gt, max_dt=args.max_dt, align=args.align, delta=args.delta)
    if args.json:
        print(json.dumps(e.to_dict(), indent=2))
        return 0
    rows = [("poses compared", f"{e.num_poses} (of {e.num_estimated} estimated, {e.num_ground_truth} ground truth)"),
            (f"ATE RMSE ({e.align})", f"{e.ate_rmse:.4f}"), ("ATE median", f"{e.ate_median:.4f}"),
            ("ATE max", f"{e.ate_max:.4f}"), (f"RPE translation RMSE (delta {e.delta})", f"{e.rpe_trans_rmse:.4f}"),
            (f"RPE rotation mean deg (delta {e.delta})", f"{e.rpe_rot_deg:.3f}"),
            ("alignment scale", f"{e.scale:.4g}"), ("ground-truth path length", f"{e.gt_path_length:.3f}")]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0
