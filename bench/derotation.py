"""Predict again on the target derotated by the network's own rotation (a mixed result; ``predict(derotate=K)``).

The coarse levels of the flow-motion network search a window of a few pixels at 1/32-1/8 of the input, so a pair
whose flow is mostly rotational (a turning head, a panning camera) can leave that window. Derotating the target by
the rotation of a first pass (the infinite homography ``M = K R1^T K^-1`` maps the target's pixels to those of a
camera turned back by ``R1``; ``kornia.geometry.transform.warp_perspective``) leaves a pair with the translation's
parallax and the first pass's rotation error; a second ``predict`` on (source, derotated target) gives ``R', t'``,
and the pose of the original pair is ``R = R1 R'``, ``t = R1 t'``. ``--passes K`` repeats this K - 1 times, each
time derotating by the rotation so far. Outside the target's field of view the warp repeats its border pixels
(``--padding border``; ``zeros`` leaves black corners whose edge the network matches to the source's image border,
and ``reflection`` mirrors structure that is not there: both were worse).

For each held-out real pair of the teacher split (the frames' own size through ``predict``'s working size, as
``bench/eval_paired.sh``) and/or the generated held-out configuration (seed 2000), the own rotation / translation
errors of each pass and, per set and over all real pairs, the paired comparison of pass k with the first pass (on
how many pairs lower, sign test, the geometric mean of the error ratios with its bootstrap interval, Wilcoxon).

Usage::

    OMP_NUM_THREADS=1 python bench/derotation.py --passes 3 --sets real      # about 3 minutes on one core
    OMP_NUM_THREADS=1 python bench/derotation.py --passes 3 --sets heldout64
    # another weights file's passes against the shipped file's first pass, pair by pair
    OMP_NUM_THREADS=1 python bench/derotation.py --passes 3 --sets real,heldout64 --json out/derot_shipped.json
    OMP_NUM_THREADS=1 python bench/derotation.py --weights W.pt --passes 3 --sets real,heldout64 \\
        --against out/derot_shipped.json
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys

import torch
from kornia.geometry.transform import warp_perspective

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset
from fmnet.derotation import derotate_images, derotation_homography
from fmnet.stats import paired_log_ratio, sign_test_p

REAL = "../shared/data/real"
SETS = {"7scenes": (640, 480), "hololens": (540, 360), "kitti": (1241, 376), "tum_xyz": (640, 480)}
# held-out real pairs no weights file was chosen on (bench/eval_paired.sh), not in the "all real" lines
FRESH = {"tum_rpy": (640, 480), "kitti_right": (1241, 376)}


def derotated_poses(model: fmnet.FMD, src: torch.Tensor, tgt: torch.Tensor, K: torch.Tensor, passes: int,
                    padding: str = "border") -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The pose ``(R (B, 3, 3), t (B, 3))`` of ``src (B, 3, H, W)`` to ``tgt (B, 3, H, W)`` after each pass."""
    r = model.predict(src, tgt[:, None], K)
    R_acc, t = r.R[:, 0].double(), r.t[:, 0].double()
    out = [(R_acc, t)]
    H, W = tgt.shape[-2:]
    Kd = K.double()
    for _ in range(passes - 1):
        M = derotation_homography(Kd, R_acc)  # target pixel -> turned-back camera pixel
        if padding == "crop":
            warped = warp_perspective(tgt, M.to(tgt.dtype), (H, W), padding_mode="zeros")
            x0, y0, x1, y1 = _valid_box(M, H, W)
            Kc = K.clone()
            Kc[:, 0, 2] -= x0
            Kc[:, 1, 2] -= y0
            r = model.predict(src[..., y0:y1, x0:x1], warped[:, None, :, y0:y1, x0:x1], Kc)
        elif padding == "border":  # as FMD.predict(derotate=...) does
            r = model.predict(src, derotate_images(tgt, M)[0][:, None], K)
        else:
            warped = warp_perspective(tgt, M.to(tgt.dtype), (H, W), padding_mode=padding)
            r = model.predict(src, warped[:, None], K)
        t = (R_acc @ r.t[:, 0].double()[..., None])[..., 0]
        R_acc = R_acc @ r.R[:, 0].double()
        out.append((R_acc, t))
    return out


def _valid_box(M: torch.Tensor, H: int, W: int, step: int = 4) -> tuple[int, int, int, int]:
    """The central window ``x0, y0, x1, y1`` (margins grown in ``step`` px, each side on its own) in which every
    pixel of the warp by ``M (1, 3, 3)`` comes from inside the target."""
    ones = torch.ones(1, 1, H, W, dtype=torch.float32)
    valid = warp_perspective(ones, M.float(), (H, W), padding_mode="zeros")[0, 0] > 0.999
    x0, y0, x1, y1 = 0, 0, W, H
    while x1 - x0 > 64 and y1 - y0 > 64 and not bool(valid[y0:y1, x0:x1].all()):
        win = valid[y0:y1, x0:x1]
        bad = {"left": (~win[:, :step]).sum(), "right": (~win[:, -step:]).sum(), "top": (~win[:step]).sum(),
               "bottom": (~win[-step:]).sum()}
        side = max(bad, key=lambda k: int(bad[k]))
        if side == "left":
            x0 += step
        elif side == "right":
            x1 -= step
        elif side == "top":
            y0 += step
        else:
            y1 -= step
    return x0, y0, x1, y1


def _compare(name: str, rows: list[dict], passes: int, base: list[dict] | None = None) -> None:
    """Pass k of ``rows`` against pass 1 of ``base`` (default: of ``rows`` itself), pair by pair."""
    base = rows if base is None else base
    if len(base) != len(rows):
        raise SystemExit(f"--against: {name} has {len(base)} pairs there and {len(rows)} here")
    for k in range(1 if base is rows else 0, passes):
        for q in ("rot", "trans"):
            a, b = [r[q][0] for r in base], [r[q][k] for r in rows]
            lower, n = sum(y < x for x, y in zip(a, b)), sum(y != x for x, y in zip(a, b))
            pr = paired_log_ratio(a, b)
            iv = "" if pr["interval"] is None else f" [{pr['interval'][0]:.2f}, {pr['interval'][1]:.2f}]"
            wp = "" if pr["wilcoxon_p"] is None else f", Wilcoxon p = {pr['wilcoxon_p']:.2g}"
            print(f"| {name} | {len(rows)} | {k + 1} | {q} | {statistics.median(a):.2f} -> {statistics.median(b):.2f} | "
                  f"{lower}/{n} (p = {sign_test_p(lower, n):.2g}) | {pr['ratio']:.2f}{iv}{wp} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="weights file (default: the shipped weights)")
    p.add_argument("--passes", type=int, default=3)
    p.add_argument("--padding", default="border", choices=("border", "zeros", "reflection", "crop"))
    p.add_argument("--sets", default="real", help="comma-separated: real (the 44 held-out real pairs), fresh (the 14 "
                   "of TUM rpy and KITTI's right camera, never used to choose), heldout (16 generated scenes), "
                   "heldout64 (64), heldout64b (64 more of the same configuration, seed 3000: a second draw kept for final "
                   "decisions, first used 2026-12-25), heldout64c (a third draw, seed 4000)")
    p.add_argument("--quiet", action="store_true", help="no per-pair lines")
    p.add_argument("--json", default=None, help="write the per-pair errors of every pass there")
    p.add_argument("--load", default=None, help="read the per-pair errors from a --json file instead of running "
                   "the network (its --passes; --sets is ignored): to compare two files again with --against")
    p.add_argument("--against", default=None, help="a --json file of another weights file: compare every pass "
                   "here with its first pass (the same pairs), instead of with this file's first pass")
    args = p.parse_args(argv)
    if args.passes < 2:
        p.error("--passes must be >= 2")
    logging.basicConfig(level=logging.WARNING)
    groups: dict[str, list[dict]] = {}
    if args.load:
        with open(args.load) as fh:
            loaded = json.load(fh)
        groups, args.passes, args.sets = loaded["sets"], loaded["passes"], ""
    else:
        model = fmnet.load(args.weights)
        model.default_precision = "fp32"  # as the stored records (out/derot) were made, whatever the CPU

    def score(name: str, s: dict) -> None:
        T = s["T_tgt_src"][0].double()
        with torch.no_grad():
            poses = derotated_poses(model, s["source"][None], s["targets"][:1], s["K"][None], args.passes,
                                    args.padding)
        R1 = poses[0][0]
        angle = float(fmgeo.rotation_error_deg(R1, torch.eye(3, dtype=R1.dtype)[None]))  # |R1|
        row = {"angle": angle, "rot": [float(fmgeo.rotation_error_deg(R, T[None, :3, :3])) for R, _ in poses],
               "trans": [float(fmgeo.translation_error_deg(t, T[None, :3, 3])) for _, t in poses]}
        groups.setdefault(name, []).append(row)
        if not args.quiet:
            print(f"{name} {len(groups[name]) - 1}: |R1| {angle:.1f} deg, rot {' -> '.join(f'{v:.2f}' for v in row['rot'])}, "
                  f"trans {' -> '.join(f'{v:.1f}' for v in row['trans'])}", flush=True)

    for which in filter(None, args.sets.split(",")):
        if which in ("real", "fresh"):
            for name, size in (SETS if which == "real" else FRESH).items():
                ds = make_dataset("teacher", REAL, num_views=2, size=size, split="val", only=[name],
                                  cache_dir="runs/teacher_cache", progress=False)
                for i in range(len(ds)):
                    score(name, ds[i])
        elif which in ("heldout", "heldout64", "heldout64b", "heldout64c"):
            ds = make_dataset("synthetic", None, num_views=2, size=(320, 256), preset="heldout",
                              seed={"heldout64b": 3000, "heldout64c": 4000}.get(which, 2000),
                              length=16 if which == "heldout" else 64)
            for i in range(len(ds)):
                score(which, ds[i])
        else:
            p.error(f"--sets: unknown set {which!r}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"weights": args.weights, "passes": args.passes, "padding": args.padding, "sets": groups}, fh)
    other = None
    if args.against:
        with open(args.against) as fh:
            other = json.load(fh)["sets"]
        missing = sorted(set(groups) - set(other))
        if missing:
            raise SystemExit(f"--against {args.against}: no pairs of {missing} there")
    what = f"the first pass of {args.against}" if other else "pass 1"
    print(f"\nmedian own rotation / translation error (deg), pass k against {what} ({args.padding} padding)\n")
    print("| set | pairs | pass | error | median | lower on | B/A [95%] |")
    print("|---|---|---|---|---|---|---|")
    for name, rows in groups.items():
        _compare(name, rows, args.passes, None if other is None else other[name])
    real = [n for n in groups if n in SETS]
    if len(real) > 1:
        _compare("all real", [r for n in real for r in groups[n]], args.passes,
                 None if other is None else [r for n in real for r in other[n]])
    return 0


if __name__ == "__main__":
    sys.exit(main())
