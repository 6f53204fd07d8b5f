"""Time per pair of the baselines: classic pose, classic depth (plane sweep + SGM), and COLMAP, at two sizes.

Input: the 7-Scenes redkitchen pair 500 -> 520 of ../shared/data/real (0.16 m baseline, 10 deg rotation), resized
to each size with K scaled to match; every figure is the median over ``--repeats`` runs after one warm-up run, on
``--threads`` CPU threads. The classic depth alone runs with the ground-truth pose and a 0.5-5 m range; the method
totals include everything (features, pose, scale, depth range from the sparse points, sweep).

(This file is not called ``bench/baselines.py``: a script of that name in bench/ would shadow the ``baselines``
package for every script run as ``python bench/<name>.py``, itself included.)

    .venv/bin/python bench/baseline_methods.py [--data ../shared/data/real] [--sizes 320x256,640x480]
        [--repeats 3] [--threads 1] [--no-colmap] [--quiet]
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
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _load_pair(data: Path):
    root = data / "7scenes_redkitchen"
    if not root.is_dir():
        raise FileNotFoundError(f"--data: {root} not found")
    imgs = [cv2.cvtColor(cv2.imread(str(root / f"frame-{i:06d}.color.jpg")), cv2.COLOR_BGR2RGB) for i in (500, 520)]
    poses = [np.loadtxt(root / f"frame-{i:06d}.pose.txt") for i in (500, 520)]
    K = np.loadtxt(root / "camera-intrinsics.txt")
    return imgs[0], imgs[1], K, np.linalg.inv(poses[1]) @ poses[0]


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
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "real")
    ap.add_argument("--sizes", default="320x256,640x480", help="comma-separated WxH sizes")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch / OpenCV / COLMAP threads")
    ap.add_argument("--no-colmap", action="store_true", help="skip COLMAP")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    img_src, img_tgt, K0, T = _load_pair(args.data)
    H0, W0 = img_src.shape[:2]
    rows = []
    sizes = [_size(s) for s in args.sizes.split(",")]
    for W, H in tqdm(sizes, disable=args.quiet, desc="sizes"):
        src = cv2.resize(img_src, (W, H), interpolation=cv2.INTER_AREA)
        tgt = cv2.resize(img_tgt, (W, H), interpolation=cv2.INTER_AREA)
        K = fmgeo.scale_intrinsics(torch.tensor(K0), W / W0, H / H0)
        row = {"size": f"{W}x{H}"}
        row["pose"] = _median_time(lambda: estimate_pose(src, tgt, K), args.repeats)
        row["depth"] = _median_time(lambda: plane_sweep_sgm(src, tgt[None], K, T[:3, :3][None], T[:3, 3][None],
                                                            min_depth=0.5, max_depth=5.0), args.repeats)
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
