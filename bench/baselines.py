"""Time per pair of the baselines: classic pose, classic depth (plane sweep + SGM), and COLMAP, at two sizes.

Inputs are the rendered room of the baseline tests (one source, one target, moderate motion), resized to each
size; every figure is the median over ``--repeats`` runs after one warm-up run, on ``--threads`` CPU threads.

    .venv/bin/python bench/baselines.py [--sizes 320x256,640x480] [--repeats 3] [--threads 1] [--no-colmap] [--quiet]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import cv2
import numpy as np
import torch
from tqdm import tqdm

import fmgeo
from baselines.classic import ClassicMethod, estimate_pose, plane_sweep_sgm
from tests.baselines._scenes import make_sequence


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def _median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="320x256,640x480", help="comma-separated WxH sizes")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch / OpenCV / COLMAP threads")
    ap.add_argument("--no-colmap", action="store_true", help="skip COLMAP")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    base = make_sequence(640, 512)
    rows = []
    sizes = [_size(s) for s in args.sizes.split(",")]
    for W, H in tqdm(sizes, disable=args.quiet, desc="sizes"):
        sx, sy = W / 640, H / 512
        src = cv2.resize(base.source, (W, H), interpolation=cv2.INTER_AREA)
        tgt = cv2.resize(base.targets[0], (W, H), interpolation=cv2.INTER_AREA)
        K = fmgeo.scale_intrinsics(torch.tensor(base.K), sx, sy)
        T = base.T_tgt_src[0]
        row = {"size": f"{W}x{H}"}
        row["pose"] = _median_time(lambda: estimate_pose(src, tgt, K), args.repeats)
        row["depth"] = _median_time(lambda: plane_sweep_sgm(src, tgt[None], K, T[:3, :3][None], T[:3, 3][None],
                                                            min_depth=2.0, max_depth=12.0), args.repeats)
        to_t = lambda im: torch.from_numpy(im).permute(2, 0, 1).float() / 255  # noqa: E731
        method = ClassicMethod()
        row["classic"] = _median_time(lambda: method(to_t(src), to_t(tgt)[None], K), args.repeats)
        if not args.no_colmap:
            from baselines.colmap import ColmapConfig, ColmapMethod

            cm_pose = ColmapMethod(ColmapConfig(num_threads=args.threads, depth=False))
            cm = ColmapMethod(ColmapConfig(num_threads=args.threads))
            row["colmap_pose"] = _median_time(lambda: cm_pose(to_t(src), to_t(tgt)[None], K), args.repeats)
            row["colmap"] = _median_time(lambda: cm(to_t(src), to_t(tgt)[None], K), args.repeats)
        rows.append(row)
    cols = [("size", "size"), ("pose", "classic pose (s)"), ("depth", "classic depth (s)"),
            ("classic", "ClassicMethod total (s)")]
    if not args.no_colmap:
        cols += [("colmap_pose", "COLMAP SfM (s)"), ("colmap", "ColmapMethod total (s)")]
    print("| " + " | ".join(c[1] for c in cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(r[k] if k == "size" else f"{r[k]:.2f}" for k, _ in cols) + " |")
    print(f"\n{args.threads} thread(s), median of {args.repeats} runs after a warm-up; one target; "
          f"depth: {ClassicMethod().config.sweep.num_planes} planes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
