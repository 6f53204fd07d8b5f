"""Benchmark: does ``fmgeo.pose_uncertainty_from_flow`` of the network's own flow say how wrong its pose is?

For each pair, ``FMD.predict`` (fp32, the shipped weights or ``--weights``) gives the pose and the flow at the working
size; the first-order uncertainty of that pose from that flow (independent pixels, uncalibrated) is set beside the
true error. Dense flow errors are correlated, so the raw sigmas are too small by a factor; ``--calibrate`` measures
the factors on generated scenes of the *training* configuration (the ``wide`` preset, seed 5000, never a
validation or held-out draw): the factor that makes the median of ``error / sigma`` what it is for an isotropic
Gaussian error whose RMS is sigma (0.888 for the 3-d rotation error, 0.833 for the 2-d direction error).
The factors enter the evaluation with ``--factors`` (default: the ones measured for the shipped weights).

Then, on the held-out sets (the 44 real pairs of ``bench/eval_paired.sh``, the 14 fresh ones, heldout64c), per set:
the median of ``error / sigma`` with the factors applied (ideal 0.89 / 0.83), the share of pairs whose error is within
sigma and 2 sigma (ideal about 0.57 / 0.97 for the translation, 0.61 / 0.99 for the rotation), the rank correlation
of sigma with the error, and that of ``FMDResult.rotation_ratio`` (the reliability signal predict already had) and of
the estimated rotation angle (a trivial predictor the sigma has to beat).

Usage:
    OMP_NUM_THREADS=1 python bench/pose_uncertainty.py --calibrate            # about 2 minutes on one core
    OMP_NUM_THREADS=1 python bench/pose_uncertainty.py --sets real,fresh,heldout64c
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys

import torch

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset

REAL = "../shared/data/real"
SETS = {"7scenes": (640, 480), "hololens": (540, 360), "kitti": (1241, 376), "tum_xyz": (640, 480)}
FRESH = {"tum_rpy": (640, 480), "kitti_right": (1241, 376)}
IDEAL_MEDIAN = {"rot": 0.888, "trans": 0.833}  # median |e| / RMS |e| of an isotropic Gaussian in 3-d / 2-d


def _spearman(a: list[float], b: list[float]) -> float:
    def ranks(x: list[float]) -> list[float]:
        order = sorted(range(len(x)), key=lambda i: x[i])
        r = [0.0] * len(x)
        for k, i in enumerate(order):
            r[i] = float(k)
        return r
    ra, rb = ranks(a), ranks(b)
    ma, mb = statistics.fmean(ra), statistics.fmean(rb)
    num = sum((x - ma) * (y - mb) for x, y in zip(ra, rb))
    den = (sum((x - ma) ** 2 for x in ra) * sum((y - mb) ** 2 for y in rb)) ** 0.5
    return num / den if den > 0 else float("nan")


def _within(ratios: list[float], k: float) -> float:
    """Share of the pairs whose error is at most ``k`` sigma."""
    return sum(v <= k for v in ratios) / len(ratios)


def _ratios(rows: list[dict], rot_f: float = 1.0, trans_f: float = 1.0) -> tuple[list[float], list[float]]:
    """Each pair's rotation and translation error over its sigma (times the factors; the translation's at most 180)."""
    rs = [r["rot"] / max(rot_f * r["rot_sigma"], 1e-12) for r in rows]
    ts = [r["trans"] / max(min(180.0, trans_f * r["trans_sigma"]), 1e-12) for r in rows]
    return rs, ts


def _rho(rows: list[dict], a: str, b: str) -> float:
    """Rank correlation of two columns of the rows."""
    return _spearman([r[a] for r in rows], [r[b] for r in rows])


def score(model: fmnet.FMD, s: dict) -> dict:
    """Errors, raw sigmas and rotation ratio of one pair (the first target). The inputs are shrunk to predict's
    working size here as ``FMD.predict`` does it (antialiased bilinear, K scaled), so the flow the uncertainty is
    computed from is the network's own at the size it ran."""
    T = s["T_tgt_src"][0].double()
    src, tgt, K = s["source"][None], s["targets"][:1], s["K"][None]
    H, W = src.shape[-2:]
    w, h = fmnet.model._working_size("auto", int(W), int(H), model.working_pixels)
    if (w, h) != (W, H):
        def shrink(x: torch.Tensor) -> torch.Tensor:
            return torch.nn.functional.interpolate(x, size=(h, w), mode="bilinear", align_corners=False,
                                                   antialias=True).clamp_(0.0, 1.0)
        src, tgt, K = shrink(src), shrink(tgt), fmgeo.scale_intrinsics(K, w / W, h / H)
    with torch.no_grad():
        r = model.predict(src, tgt[None], K, working_size=None)
        u = fmgeo.pose_uncertainty_from_flow(r.flows[0].double(), K.double(), r.R[0].double(), r.t[0].double())
    return {"rot": float(fmgeo.rotation_error_deg(r.R[0].double(), T[None, :3, :3])),
            "trans": float(fmgeo.translation_error_deg(r.t[0].double(), T[None, :3, 3])),
            "rot_sigma": float(u.rotation_sigma_deg[0]), "trans_sigma": float(u.translation_sigma_deg[0]),
            "rotation_ratio": float(r.rotation_ratio[0, 0]),
            "angle": float(fmgeo.rotation_error_deg(r.R[0].double(), torch.eye(3, dtype=torch.float64)[None])),
            "flagged": not bool(r.translation_observable[0, 0])}


def _rows(model: fmnet.FMD, which: str) -> list[dict]:
    out = []
    if which in ("real", "fresh"):
        for name, size in (SETS if which == "real" else FRESH).items():
            ds = make_dataset("teacher", REAL, num_views=2, size=size, split="val", only=[name],
                              cache_dir="runs/teacher_cache", progress=False)
            out += [dict(score(model, ds[i]), set=name) for i in range(len(ds))]
    elif which in ("heldout64", "heldout64b", "heldout64c", "train64"):
        seed = {"heldout64": 2000, "heldout64b": 3000, "heldout64c": 4000, "train64": 5000}[which]
        ds = make_dataset("synthetic", None, num_views=2, size=(320, 256),
                          preset="wide" if which == "train64" else "heldout", seed=seed, length=64)
        out += [dict(score(model, ds[i]), set=which) for i in range(len(ds))]
    else:
        raise SystemExit(f"unknown set {which!r}")
    return out


def _classic(args: argparse.Namespace) -> int:
    """The classic pose's errors against the first-order sigmas of its inliers, per set."""
    from baselines.classic.errors import ClassicFailure
    from baselines.classic.pose import estimate_two_view

    groups: dict[str, list[dict]] = {}
    for which in filter(None, args.sets.split(",")):
        if which not in ("real", "fresh"):
            continue  # the generated sets: the classic pipeline's own errors there are not the question
        for name, size in (SETS if which == "real" else FRESH).items():
            ds = make_dataset("teacher", REAL, num_views=2, size=size, split="val", only=[name],
                              cache_dir="runs/teacher_cache", progress=False)
            for i in range(len(ds)):
                s = ds[i]
                T = s["T_tgt_src"][0].double()
                K = s["K"].double()
                try:
                    geo = estimate_two_view(s["source"], s["targets"][0], K)
                except ClassicFailure:
                    continue
                Kinv = torch.linalg.inv(K)
                def cal(p: torch.Tensor) -> torch.Tensor:  # noqa: E306
                    return (torch.cat([p.double(), torch.ones_like(p[:, :1]).double()], 1) @ Kinv.T)[None, :, :2]
                f = float(0.5 * (K[0, 0] + K[1, 1]))
                u = fmgeo.pose_covariance(cal(geo.pts_src), cal(geo.pts_tgt), geo.R[None].double(),
                                          geo.t[None].double(), sigma=1.0 / f)
                groups.setdefault(name, []).append({
                    "rot": float(fmgeo.rotation_error_deg(geo.R[None].double(), T[None, :3, :3])),
                    "trans": float(fmgeo.translation_error_deg(geo.t[None].double(), T[None, :3, 3])),
                    "rot_sigma": float(u.rotation_sigma_deg[0]), "trans_sigma": float(u.translation_sigma_deg[0]),
                    "inliers": int(geo.pts_src.shape[0])})
    print("classic pose (SIFT, MAGSAC + LO, pycolmap refinement, BA), fmgeo.pose_covariance of its inliers, no "
          "factor\n")
    print("| set | pairs solved | median rot err / sigma (0.89) | rot within 2 sigma | rank corr. rot | median trans err "
          "/ sigma (0.83) | trans within 2 sigma | rank corr. trans |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    rows_all = [r for rows in groups.values() for r in rows]
    for name, rows in list(groups.items()) + [("all", rows_all)]:
        rs, ts = _ratios(rows)
        print(f"| {name} | {len(rows)} | {statistics.median(rs):.2f} | {_within(rs, 2):.2f} | "
              f"{_rho(rows, 'rot_sigma', 'rot'):.2f} | {statistics.median(ts):.2f} | {_within(ts, 2):.2f} | "
              f"{_rho(rows, 'trans_sigma', 'trans'):.2f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(groups, fh)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None)
    p.add_argument("--calibrate", action="store_true", help="measure the factors on 64 generated training scenes")
    p.add_argument("--sets", default="real,fresh,heldout64c")
    p.add_argument("--factors", type=float, nargs=2, default=(61.13, 129.03), metavar=("ROT", "TRANS"),
                   help="factors on the raw sigmas (default: what --calibrate measured for the shipped weights on "
                        "2026-12-25)")
    p.add_argument("--json", default=None, help="write the per-pair rows there")
    p.add_argument("--classic", action="store_true",
                   help="instead: the classic pipeline's pose (baselines.classic.estimate_two_view) and "
                        "fmgeo.pose_covariance of its inlier matches (independent errors: no factor)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.classic:
        return _classic(args)
    model = fmnet.load(args.weights)
    model.default_precision = "fp32"
    if args.calibrate:
        rows = _rows(model, "train64")
        f = {k: statistics.median(r[k] / max(r[f"{k}_sigma"], 1e-12) for r in rows) / IDEAL_MEDIAN[k]
             for k in ("rot", "trans")}
        print(f"64 generated scenes of the training preset (wide, seed 5000): median error / raw sigma = "
              f"{f['rot'] * IDEAL_MEDIAN['rot']:.2f} (rotation), {f['trans'] * IDEAL_MEDIAN['trans']:.2f} "
              f"(translation)\nfactors: rotation {f['rot']:.2f}, translation {f['trans']:.2f}")
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"train64": rows, "factors": f}, fh)
        return 0
    rot_f, trans_f = args.factors
    groups: dict[str, list[dict]] = {}
    for which in filter(None, args.sets.split(",")):
        for r in _rows(model, which):
            groups.setdefault(r["set"] if which != "real" else "real (44)", []).append(r)
    print(f"factors applied: rotation {rot_f}, translation {trans_f} (--factors)\n")
    print("| set | pairs | median rot err / sigma (0.89) | rot within 1 / 2 sigma (0.61 / 0.99) | rank corr. rot sigma vs "
          "rot err | median trans err / sigma (0.83) | trans within 1 / 2 sigma (0.57 / 0.97) | rank corr. trans "
          "sigma vs trans err | rank corr. rotation_ratio vs trans err | rank corr. rotation angle vs rot err |")
    print("|---|---:|---:|---|---:|---:|---|---:|---:|---:|")
    real = groups.get("real (44)", [])
    by_set = dict(groups)
    for name in SETS:  # the real sets one by one too: a pooled correlation can come from between the sets
        rows = [r for r in real if r["set"] == name]
        if len(rows) > 2:
            by_set[f"  {name}"] = rows
    for name, rows in by_set.items():
        rs, ts = _ratios(rows, rot_f, trans_f)
        print(f"| {name} | {len(rows)} | {statistics.median(rs):.2f} | {_within(rs, 1):.2f} / {_within(rs, 2):.2f} | "
              f"{_rho(rows, 'rot_sigma', 'rot'):.2f} | {statistics.median(ts):.2f} | "
              f"{_within(ts, 1):.2f} / {_within(ts, 2):.2f} | {_rho(rows, 'trans_sigma', 'trans'):.2f} | "
              f"{_rho(rows, 'rotation_ratio', 'trans'):.2f} | {_rho(rows, 'angle', 'rot'):.2f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(groups, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main())
