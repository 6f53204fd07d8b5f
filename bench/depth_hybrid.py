"""Network depth, the triangulation of its own flow, and hybrids of the two, on every ground-truth pixel.

For each sample, ``FMD.predict`` (given the true pose with ``--pose true``, its own with ``--pose own``) gives the
network's depth ``d_net`` (scaled by the triangulation, predict's default), its flow and the parallax; the flow
triangulated with the same pose (``fmgeo.triangulate_depth``) gives ``d_tri`` where it succeeds. Scored per
sample with DeMoN's L1-rel after the least-squares scale (``fmgeo.depth_metrics``) on all ground-truth pixels:

- ``network``: ``d_net``;
- ``hard P``: ``d_tri`` where the triangulation succeeds with a parallax of at least ``P`` deg, ``d_net`` elsewhere;
- ``blend A-B``: ``log d = w log d_tri + (1 - w) log d_net`` with ``w`` rising linearly from 0 at ``A`` deg of
  parallax to 1 at ``B`` deg (0 where the triangulation fails);
- ``--compare network`` (with ``--compare W``): the network depth of another weights file, same pose source.

Each row gives the mean and median over the samples and on how many samples it is lower than the network (sign
test), per set. Sets: the held-out real pairs of the teacher split with depth ground truth (7-Scenes, HoloLens,
TUM; at the frames' own size through predict's working size) and the generated held-out configuration (seed 2000,
320x256).

Usage::

    OMP_NUM_THREADS=1 python bench/depth_hybrid.py --sets real,heldout --pose true
    OMP_NUM_THREADS=1 python bench/depth_hybrid.py --weights W.pt --sets heldout64 --pose own --quiet
    OMP_NUM_THREADS=1 python bench/depth_hybrid.py --compare W.pt --sets real,heldout --quiet   # W's depth vs shipped
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys

import torch

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset
from fmnet.stats import sign_test_p

REAL = "../shared/data/real"
SETS = {"7scenes": (640, 480), "hololens": (540, 360), "tum_xyz": (640, 480)}
FRESH = {"tum_rpy": (640, 480)}  # held-out pairs no weights file was chosen on; not in the "all real" lines
HARD = (1.0, 2.0, 4.0, 8.0)
BLENDS = ((0.5, 2.0), (1.0, 4.0), (2.0, 8.0))


def variants(d_net: torch.Tensor, d_tri: torch.Tensor, ok: torch.Tensor, parallax: torch.Tensor
             ) -> dict[str, torch.Tensor]:
    """The depths scored: ``d_net``, ``d_tri``, ``ok``, ``parallax`` are ``(1, 1, H, W)``."""
    out = {"network": d_net}
    tri = torch.where(ok, d_tri, d_net)
    for p in HARD:
        out[f"hard {p:g}"] = torch.where(ok & (parallax >= p), tri, d_net)
    for a, b in BLENDS:
        w = ((parallax - a) / (b - a)).clamp(0, 1) * ok.to(parallax)
        out[f"blend {a:g}-{b:g}"] = torch.exp(w * tri.clamp_min(1e-9).log() + (1 - w) * d_net.clamp_min(1e-9).log())
    return out


def score(model: fmnet.FMD, s: dict, pose: str, other: fmnet.FMD | None = None) -> dict[str, float]:
    src, tgt, K = s["source"][None], s["targets"][None, :1], s["K"][None]
    known = {"T_tgt_src": s["T_tgt_src"][None, :1]} if pose == "true" else {}
    r = model.predict(src, tgt, K, **known)
    gt = s["depth"].reshape(1, 1, *s["depth"].shape[-2:])
    R, t = r.R[:, 0], r.t[:, 0]
    d_tri, ok, par = fmgeo.triangulate_depth(r.flows[:, 0], K, R, t, min_parallax_deg=0.0, return_parallax=True)
    ok = ok.bool() & torch.isfinite(d_tri) & (d_tri > 0)
    out = {}
    for name, d in variants(r.depth, d_tri.reshape_as(r.depth), ok.reshape_as(r.depth),
                            par.reshape_as(r.depth)).items():
        m = fmgeo.depth_metrics(d, gt)
        out[name] = float(m["l1_rel"][0])
    if other is not None:
        out["--compare network"] = float(fmgeo.depth_metrics(other.predict(src, tgt, K, **known).depth, gt)["l1_rel"][0])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="weights file (default: the shipped weights)")
    p.add_argument("--sets", default="real,heldout", help="comma-separated: real, fresh (TUM rpy's "
                   "held-out pairs), heldout (16), heldout64, heldout64c (64 of seed 4000)")
    p.add_argument("--pose", default="true", choices=("true", "own"))
    p.add_argument("--compare", default=None, help="another weights file: its network depth on the same samples, "
                   "as the row '--compare network'")
    p.add_argument("--quiet", action="store_true", help="no per-sample lines")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    model = fmnet.load(args.weights)
    other = fmnet.load(args.compare) if args.compare else None
    for m in (model, other):  # fp32 whatever the CPU, as the figures of docs/experiments.md were made
        if m is not None:
            m.default_precision = "fp32"
    groups: dict[str, list[dict]] = {}

    def run(name: str, ds) -> None:
        for i in range(len(ds)):
            s = ds[i]
            if not bool((s["depth"] > 0).any()):
                continue
            with torch.no_grad():
                row = score(model, s, args.pose, other)
            groups.setdefault(name, []).append(row)
            if not args.quiet:
                print(f"{name} {i}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()), flush=True)

    for which in args.sets.split(","):
        if which in ("real", "fresh"):
            for name, size in (SETS if which == "real" else FRESH).items():
                run(name, make_dataset("teacher", REAL, num_views=2, size=size, split="val", only=[name],
                                       cache_dir="runs/teacher_cache", progress=False))
        elif which in ("heldout", "heldout64", "heldout64c"):  # heldout64c: a third draw (seed 4000)
            run(which, make_dataset("synthetic", None, num_views=2, size=(320, 256), preset="heldout",
                                    seed=4000 if which == "heldout64c" else 2000,
                                    length=16 if which == "heldout" else 64))
        else:
            p.error(f"--sets: unknown set {which!r}")
    print(f"\nL1-rel on all ground-truth pixels ({args.pose} pose), against the network's depth\n")
    print("| set | samples | depth | mean | median | lower than network on |")
    print("|---|---:|---|---:|---:|---|")
    real = [r for n, rows in groups.items() if n in SETS for r in rows]
    for name, rows in list(groups.items()) + ([("all real", real)] if len({n for n in groups if n in SETS}) > 1
                                              else []):
        for k in rows[0]:
            v = [r[k] for r in rows]
            base = [r["network"] for r in rows]
            lower, n = sum(a < b for a, b in zip(v, base)), sum(a != b for a, b in zip(v, base))
            vs = "" if k == "network" else f"{lower}/{n} (p = {sign_test_p(lower, n):.2g})"
            print(f"| {name} | {len(rows)} | {k} | {statistics.mean(v):.3f} | {statistics.median(v):.3f} | {vs} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
