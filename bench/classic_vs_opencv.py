"""Classic pose (ours) vs OpenCV's SIFT + findEssentialMat(USAC_MAGSAC) + recoverPose on real indoor pairs.

Both solvers get the same images and the same SIFT matches (ratio test + mutual check, RootSIFT); only the
geometry differs: ours = OpenCV USAC (MAGSAC++, 5-point) consensus + normalised 8-point LO refits (kornia) +
E = K^T F K + cheirality + pycolmap relative-pose refinement with inlier re-selection + two-view bundle adjustment.

Timing (--timing-repeats R, default 5): each TUM pair's whole pipeline, SIFT of both images and matching
included, is run R times by both methods, interleaved (ours, OpenCV, ours, ...), on one thread; the medians are
reported side by side with their ratio.
Pairs: 7-Scenes redkitchen frames 10-40 apart whose ground-truth baseline is 0.1-0.4 m, the two TUM fr1 pairs and
the ScanNet demo frames (reported per dataset). Prints a markdown table of rotation / translation-direction errors.

    .venv/bin/python bench/classic_vs_opencv.py [--data ../shared/data/real] [--max-pairs 40] [--timing-repeats 5]
                                                [--quiet]
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

import fmgeo
from baselines.classic import ClassicFailure, PoseConfig, estimate_two_view
from baselines.classic.features import match_descriptors, sift_features

REPO = Path(__file__).resolve().parents[1]


def _rgb(path: Path) -> np.ndarray:
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def seven_scenes_pairs(root: Path, gaps=(10, 20, 30, 40), b_min=0.1, b_max=0.4):
    """Yield (name, img_src, img_tgt, K, T_tgt_src) for 7-Scenes pairs with a 0.1-0.4 m baseline."""
    K = np.loadtxt(root / "camera-intrinsics.txt")
    frames = sorted(int(p.name[6:12]) for p in root.glob("frame-*.pose.txt"))
    poses = {i: np.loadtxt(root / f"frame-{i:06d}.pose.txt") for i in frames}
    for i in frames:
        for g in gaps:
            j = i + g
            if j not in poses:
                continue
            T = np.linalg.inv(poses[j]) @ poses[i]
            if b_min <= np.linalg.norm(T[:3, 3]) <= b_max:
                yield f"7scenes {i}->{j}", root / f"frame-{i:06d}.color.jpg", root / f"frame-{j:06d}.color.jpg", K, T


def tum_pairs(root: Path):
    """Yield the TUM fr1 pairs (prev -> curr), K = ROS default 525 (images not undistorted)."""
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    for case in sorted(root.glob("case_*")):
        def c2w(name):
            v = np.loadtxt(case / name).reshape(-1)
            T = np.eye(4)
            T[:3, :3] = fmgeo.quaternion_to_matrix(torch.from_numpy(v[[6, 3, 4, 5]])).numpy()  # xyzw -> wxyz
            T[:3, 3] = v[:3]
            return T
        T = np.linalg.inv(c2w("pose_curr.txt")) @ c2w("pose_prev.txt")
        yield f"tum {case.name}", case / "img_prev.png", case / "img_curr.png", K, T


def scannet_pairs(root: Path):
    """Yield all ordered-by-id pairs of the ScanNet demo frames."""
    K = np.loadtxt(root / "intrinsic" / "intrinsic_depth.txt")[:3, :3]
    ids = sorted(p.stem for p in (root / "color").glob("*.png"))
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            Ta = np.loadtxt(root / "pose" / f"{ids[a]}.txt")
            Tb = np.loadtxt(root / "pose" / f"{ids[b]}.txt")
            yield (f"scannet {ids[a]}->{ids[b]}", root / "color" / f"{ids[a]}.png", root / "color" / f"{ids[b]}.png",
                   K, np.linalg.inv(Tb) @ Ta)


def opencv_pose(p_src: np.ndarray, p_tgt: np.ndarray, K: np.ndarray, threshold: float = 1.0):
    """OpenCV's essential matrix with USAC_MAGSAC and recoverPose: (R, t) of T_tgt_src or None."""
    K = np.ascontiguousarray(K, dtype=np.float64)  # USAC silently returns None for a non-contiguous K
    E, mask = cv2.findEssentialMat(p_src, p_tgt, K, method=cv2.USAC_MAGSAC, prob=0.9999, threshold=threshold)
    if E is None or E.shape[0] < 3 or E.shape[0] % 3 or E.shape[1] != 3:
        return None
    best = None
    for k in range(E.shape[0] // 3):  # several stacked solutions: keep the one recoverPose likes best
        n_good, R, t, _ = cv2.recoverPose(E[3 * k:3 * k + 3], p_src, p_tgt, K, mask=mask.copy())
        if best is None or n_good > best[0]:
            best = (n_good, R, t.reshape(3))
    return best[1], best[2]


def _err(R, t, T):
    Rg = torch.as_tensor(T[:3, :3])
    tg = torch.as_tensor(T[:3, 3])
    return (float(fmgeo.rotation_error_deg(torch.as_tensor(R, dtype=torch.float64), Rg)),
            float(fmgeo.translation_error_deg(torch.as_tensor(t, dtype=torch.float64), tg)))


def run(data: Path, max_pairs: int, quiet: bool, cv_threshold: float) -> list[dict]:
    config = PoseConfig()
    pairs = []
    s7 = list(seven_scenes_pairs(data / "7scenes_redkitchen"))
    if len(s7) > max_pairs:  # spread evenly over the sequence
        s7 = [s7[k] for k in np.linspace(0, len(s7) - 1, max_pairs).round().astype(int)]
    pairs += s7 + list(tum_pairs(data / "tum_fr1_xyz_pairs")) + list(scannet_pairs(data / "scannet_demo"))
    rows = []
    for name, ps, pt, K, T in tqdm(pairs, disable=quiet, desc="pairs"):
        a, b = _rgb(ps), _rgb(pt)
        fa, fb = sift_features(a, config.sift), sift_features(b, config.sift)
        idx = match_descriptors(fa.descriptors, fb.descriptors, config.sift.ratio, config.sift.mutual)
        p_src, p_tgt = fa.keypoints[idx[:, 0]], fb.keypoints[idx[:, 1]]
        row = {"dataset": name.split()[0], "pair": name, "baseline_m": float(np.linalg.norm(T[:3, 3])),
               "matches": len(idx)}
        t0 = time.perf_counter()
        try:
            geo = estimate_two_view(a, b, K, config, features_src=fa)
            row["ours"] = _err(geo.R, geo.t, T)
        except ClassicFailure as e:
            logging.getLogger(__name__).info("%s: classic failed: %s", name, e)
            row["ours"] = None
        row["ours_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        cv = opencv_pose(p_src, p_tgt, K, cv_threshold) if len(idx) >= 8 else None
        row["opencv"] = _err(*cv, T) if cv is not None else None
        row["opencv_s"] = time.perf_counter() - t0
        rows.append(row)
        logging.getLogger(__name__).info("%s: %s", name, row)
    return rows


def opencv_whole(a: np.ndarray, b: np.ndarray, K: np.ndarray, config: PoseConfig, threshold: float = 1.0):
    """OpenCV's whole pipeline on two images: SIFT of both, the same matching, findEssentialMat + recoverPose."""
    fa, fb = sift_features(a, config.sift), sift_features(b, config.sift)
    idx = match_descriptors(fa.descriptors, fb.descriptors, config.sift.ratio, config.sift.mutual)
    return opencv_pose(fa.keypoints[idx[:, 0]], fb.keypoints[idx[:, 1]], K, threshold)


def timing(data: Path, repeats: int, cv_threshold: float) -> list[dict]:
    """Whole-pipeline seconds per TUM pair, ours and OpenCV interleaved; medians over ``repeats`` runs."""
    config = PoseConfig()
    out = []
    for name, ps, pt, K, T in tum_pairs(data / "tum_fr1_xyz_pairs"):
        a, b = _rgb(ps), _rgb(pt)
        ours, cv = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            geo = estimate_two_view(a, b, K, config)
            ours.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            res = opencv_whole(a, b, K, config, cv_threshold)
            cv.append(time.perf_counter() - t0)
        out.append({"pair": name, "ours_s": float(np.median(ours)), "opencv_s": float(np.median(cv)),
                    "ours_err": _err(geo.R, geo.t, T), "opencv_err": _err(*res, T) if res is not None else None})
    return out


def table(rows: list[dict]) -> str:
    """Errors per dataset over the pairs each method solved, then over the pairs both solved."""
    out = ["| data | pairs | baseline (m) | method | rot. median | rot. mean | transl. median | transl. mean | failed |",
           "|---|---|---|---|---|---|---|---|---|"]
    for ds in sorted({r["dataset"] for r in rows}):
        sub = [r for r in rows if r["dataset"] == ds]
        both = [r for r in sub if r["ours"] is not None and r["opencv"] is not None]
        for subset, tag in ((sub, ""), (both, " (both solved)")):
            if tag and (len(both) == len(sub) or not both):
                continue
            base = np.array([r["baseline_m"] for r in subset])
            for m, label in (("ours", "classic (ours)"), ("opencv", "OpenCV MAGSAC")):
                ok = [r[m] for r in subset if r[m] is not None]
                e = np.array(ok) if ok else np.full((1, 2), np.nan)
                out.append(f"| {ds}{tag} | {len(subset)} | {base.min():.2f}-{base.max():.2f} | {label} | "
                           f"{np.median(e[:, 0]):.2f} | {e[:, 0].mean():.2f} | {np.median(e[:, 1]):.2f} | "
                           f"{e[:, 1].mean():.2f} | {len(subset) - len(ok)} |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "real")
    ap.add_argument("--max-pairs", type=int, default=40, help="7-Scenes pairs at most (spread over the sequence)")
    ap.add_argument("--opencv-threshold", type=float, default=1.0,
                    help="findEssentialMat threshold in pixels (OpenCV's default: 1.0)")
    ap.add_argument("--per-pair", action="store_true", help="also print every pair's errors")
    ap.add_argument("--timing-repeats", type=int, default=5,
                    help="whole-pipeline runs per TUM pair and method for the timing table (0: skip)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    if not args.data.is_dir():
        raise FileNotFoundError(f"--data: {args.data} is not a directory")
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    rows = run(args.data, args.max_pairs, args.quiet, args.opencv_threshold)
    if args.per_pair:
        for r in rows:
            fmt = lambda e: "failed" if e is None else f"{e[0]:6.2f} {e[1]:6.2f}"  # noqa: E731
            print(f"{r['pair']:24s} b={r['baseline_m']:.3f} m  matches {r['matches']:4d}  ours {fmt(r['ours'])}  "
                  f"opencv {fmt(r['opencv'])}")
        print()
    print(f"OpenCV findEssentialMat threshold: {args.opencv_threshold} px; ours: RANSAC threshold "
          f"{PoseConfig().ransac.threshold} px (Sampson)\n")
    print(table(rows))
    ours_t = np.mean([r["ours_s"] for r in rows])
    cv_t = np.mean([r["opencv_s"] for r in rows])
    print(f"\nmean time per pair (1 thread): ours {ours_t:.3f} s (incl. target SIFT and matching), OpenCV geometry "
          f"{cv_t:.4f} s")
    if args.timing_repeats > 0:
        print(f"\nwhole pipeline per TUM pair (SIFT of both images + matching + geometry; 1 thread; median of "
              f"{args.timing_repeats}, interleaved):\n")
        print("| pair | ours (s) | OpenCV (s) | ratio | ours rot. / transl. (deg) | OpenCV rot. / transl. (deg) |")
        print("|---|---|---|---|---|---|")
        fmt = lambda e: "failed" if e is None else f"{e[0]:.2f} / {e[1]:.2f}"  # noqa: E731
        for r in timing(args.data, args.timing_repeats, args.opencv_threshold):
            print(f"| {r['pair']} | {r['ours_s']:.3f} | {r['opencv_s']:.3f} | {r['ours_s'] / r['opencv_s']:.2f} | "
                  f"{fmt(r['ours_err'])} | {fmt(r['opencv_err'])} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
