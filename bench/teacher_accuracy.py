"""Benchmark: how good the classic-pipeline teacher's labels are against the ground truth of the real sets.

For every real training item of the ``teacher`` dataset (the cache is reused; missing pairs are computed), the
teacher's pose against the loader's ground-truth pose (rotation and translation direction errors, degrees), the
share of pixels with confident teacher depth, and, where the set has depth ground truth, the L1-rel of the teacher
depth after the least-squares scale on the pixels both have. Medians per source (and the number of pairs skipped
by the teacher).

Command (one thread)::

    OMP_NUM_THREADS=1 python bench/teacher_accuracy.py --data ../shared/data/real --cache runs/teacher_cache
"""

from __future__ import annotations

import argparse
import logging
import statistics
from collections import defaultdict

import torch

import fmgeo
from fmnet.data import make_dataset
from fmnet.train import parse_size


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="../shared/data/real", help="root of the real sets")
    p.add_argument("--cache", default="runs/teacher_cache", help="teacher cache folder")
    p.add_argument("--size", default="192x160", help="network size WxH")
    p.add_argument("--only", default="", help="comma list of source names (default all)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(1)
    kw = {"only": args.only.split(",")} if args.only else {}
    ds = make_dataset("teacher", args.data, size=parse_size(args.size, "--size"), split="train",
                      cache_dir=args.cache, progress=not args.quiet, **kw)
    rows = defaultdict(lambda: defaultdict(list))
    for i in range(len(ds)):
        name, gt = ds.ground_truth(i)
        s = ds[i]
        T, T_gt = s["T_tgt_src"][0].double(), gt["T_tgt_src"][0].double()
        r = rows[name]
        r["rot"].append(float(fmgeo.rotation_error_deg(T[None, :3, :3], T_gt[None, :3, :3])))
        r["trans"].append(float(fmgeo.translation_error_deg(T[None, :3, 3], T_gt[None, :3, 3])))
        d = s["depth"][0].double()
        r["cover"].append(float((d > 0).double().mean()))
        if gt["has_depth"]:
            g = gt["depth"][0].double()
            m = (d > 0) & (g > 0)
            if int(m.sum()) > 20:
                a, b = d[m], g[m]
                scale = float((a * b).sum() / (a * a).sum())
                r["l1rel"].append(float(((scale * a - b).abs() / b).mean()))
    skipped = defaultdict(int)
    for label, _ in ds.skipped:
        skipped[label.split(":", 1)[0]] += 1
    print("| source | pairs | skipped | teacher rot (deg, median) | teacher trans (deg, median) | confident depth "
          "(share, median) | teacher depth L1-rel (median) |")
    print("|---|---|---|---|---|---|---|")
    med = lambda v: f"{statistics.median(v):.3g}" if v else "-"  # noqa: E731
    for name, r in rows.items():
        print(f"| {name} | {len(r['rot'])} | {skipped[name]} | {med(r['rot'])} | {med(r['trans'])} | "
              f"{med(r['cover'])} | {med(r['l1rel'])} |")


if __name__ == "__main__":
    main()
