"""Is ``FMDResult.rotation_ratio`` a reliability signal for the network's own translation?

For each pair of the held-out frame ranges of the teacher split (7-Scenes and HoloLens at their own size, through
``predict``'s working size), the whole KITTI stretch (gap 2, 1241x376) and the generated held-out configuration
(seed 2000, 320x256), this runs ``FMD.predict`` without a pose and prints, per set and threshold, the number of
pairs and the median own translation error (degrees) below and at or above the threshold, and Spearman's rank
correlation of the ratio with the error.

Usage::

    OMP_NUM_THREADS=1 python bench/rotation_ratio_reliability.py [--weights W]     # about 4 minutes on one core
"""

from __future__ import annotations

import argparse
import logging
import sys

import numpy as np
import torch

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset

REAL = "../shared/data/real"
SETS = (
    ("indoor held-out (7-Scenes, HoloLens)", [
        ("teacher", REAL, {"split": "val", "only": ["7scenes"], "cache_dir": "runs/teacher_cache", "progress": False},
         (640, 480)),
        ("teacher", REAL, {"split": "val", "only": ["hololens"], "cache_dir": "runs/teacher_cache", "progress": False},
         (540, 360))]),
    ("KITTI stretch (gap 2)", [("kitti", f"{REAL}/kitti_odometry_stretch", {"gap": 2, "camera": 0}, (1241, 376))]),
    ("generated held-out", [("synthetic", None, {"preset": "heldout", "seed": 2000, "length": 16}, (320, 256))]),
)
THRESHOLDS = (0.03, 0.1)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(args.threads)
    model = fmnet.load(args.weights)
    print("| set | pairs | threshold | below: pairs / median transl. (deg) | at or above: pairs / median | Spearman |")
    print("|---|---|---|---|---|---|")
    for name, parts in SETS:
        ratio, err = [], []
        for fmt, path, opts, size in parts:
            ds = make_dataset(fmt, path, num_views=2, size=size, **opts)
            for i in range(len(ds)):
                s = ds[i]
                with torch.no_grad():
                    r = model.predict(s["source"][None], s["targets"][None], s["K"][None])
                t_gt = s["T_tgt_src"][None, 0, :3, 3].double()
                err.append(float(fmgeo.translation_error_deg(r.t[0, :1].double(), t_gt)))
                ratio.append(float(r.rotation_ratio[0, 0]))
        a, e = np.array(ratio), np.array(err)
        for thr in THRESHOLDS:
            lo, hi = e[a < thr], e[a >= thr]
            cell = lambda v: f"{len(v)} / {np.median(v):.1f}" if len(v) else "0 / -"  # noqa: E731
            print(f"| {name} | {len(e)} | {thr:g} | {cell(lo)} | {cell(hi)} | {spearman(a, e):.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
