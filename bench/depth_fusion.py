"""Should predict's depth be the triangulation of its own flow where the parallax determines it?

Given a pose (the true one, or the network's own), the depth network returns a residual over the triangulation of
its flow, and on real frames that residual has made the depth worse than the triangulation itself on the pixels it
covers (docs/results.md). This script measures, per set, the network's depth, the triangulation of its own flow,
and their per-pixel fusion in log depth with inverse-variance weights
(:func:`fuse_triangulation` below: weight ``(f * parallax / c)^2`` for each target's triangulation against 1 for
the network, ``c`` the ratio of the flow's pixel error to the network's relative depth error), for a grid of
``c``. L1-rel after the least-squares scale (DeMoN's protocol), mean over a sample's ground-truth pixels, then the
median over samples; "tri px" also on the triangulation's own pixels.

The predictions are cached (``--cache``) so the grid costs nothing; the ``fit`` sets (teacher split training frames,
the generator's training preset) choose ``c``, the ``test`` sets (the held-out frames, the held-out generator
configuration) report it.

Usage::

    OMP_NUM_THREADS=1 python bench/depth_fusion.py --cache out/fusion            # about 6 minutes on one core
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
import sys
from pathlib import Path

import numpy as np

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset

REAL = "../shared/data/real"
#: (name, role, format, path, options, size)
SETS = (
    ("7scenes_train", "fit", "teacher", REAL, {"split": "train", "only": ["7scenes"], "labels": "ground_truth"}, (320, 256)),
    ("hololens_train", "fit", "teacher", REAL, {"split": "train", "only": ["hololens"], "labels": "ground_truth"}, (352, 224)),
    ("generated_wide", "fit", "synthetic", None, {"preset": "wide", "seed": 3000, "length": 16}, (320, 256)),
    ("7scenes_val", "test", "teacher", REAL, {"split": "val", "only": ["7scenes"]}, (320, 256)),
    ("hololens_val", "test", "teacher", REAL, {"split": "val", "only": ["hololens"]}, (352, 224)),
    ("tum_xyz_val", "test", "teacher", REAL, {"split": "val", "only": ["tum_xyz"]}, (320, 256)),
    ("generated_heldout", "test", "synthetic", None, {"preset": "heldout", "seed": 2000, "length": 16}, (320, 256)),
)


def fuse_triangulation(depth: np.ndarray, tri: np.ndarray, ok: np.ndarray, par_deg: np.ndarray, focal: float,
                       c: float, tau: float = math.inf) -> np.ndarray:
    """``(H, W)`` log-depth average of the network's depth (weight ``c^2``) and one target's triangulation
    (weight ``(f * parallax)^2``, times ``exp(-(log(tri / depth) / tau)^2 / 2)`` with a finite ``tau``) where it is
    valid: ``c = 0`` is the triangulation wherever valid, ``c = inf`` the network."""
    if math.isinf(c):
        return depth
    ok = ok & (tri > 0) & (depth > 0)
    ln, lt = np.log(np.where(depth > 0, depth, 1.0)), np.log(np.where(ok, tri, 1.0))
    w = np.where(ok, (focal * np.radians(par_deg)) ** 2, 0.0)
    if not math.isinf(tau):
        w = w * np.exp(-0.5 * ((lt - ln) / tau) ** 2)
    total = c * c + w
    return np.where(total > 0, np.exp((c * c * ln + w * lt) / np.where(total > 0, total, 1.0)), depth)


GRID = tuple((c, tau) for c in (0.0, 2.0, 8.0) for tau in (math.inf, 0.3, 0.15)) + ((math.inf, math.inf),)


def l1_rel_scaled(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, stat: str = "mean") -> float | None:
    p, g = pred[mask].astype(np.float64), gt[mask].astype(np.float64)
    if p.size < 50:
        return None
    s = (p * g).sum() / max((p * p).sum(), 1e-12)
    e = np.abs(s * p - g) / g
    return float(np.mean(e) if stat == "mean" else np.median(e))


def predictions(model, name, fmt, path, opts, size, limit, cache: Path, pose: str) -> list[dict]:
    f = cache / f"{name}_{pose}.npz"
    if f.exists():
        z = np.load(f, allow_pickle=False)
        n = int(z["n"])
        return [{k[len(f"{i}_"):]: z[k] for k in z.files if k.startswith(f"{i}_")} for i in range(n)]
    kw = dict(opts)
    if fmt == "teacher":
        kw["cache_dir"] = "runs/teacher_cache"
        kw["progress"] = False
    ds = make_dataset(fmt, path, num_views=2, size=size, **kw)
    idx = np.linspace(0, len(ds) - 1, min(limit, len(ds))).round().astype(int)
    out = []
    for i in idx:
        s = ds[int(i)]
        src, tgt, K, T = s["source"][None], s["targets"][None], s["K"][None], s["T_tgt_src"][None]
        res = model.predict(src, tgt, K, T_tgt_src=T if pose == "true" else None, working_size=None)
        R, t = res.R[0, :1], res.t[0, :1]
        d_tri, ok, par = fmgeo.triangulate_depth(res.flows[:, 0], K, R, t, return_parallax=True)
        out.append({"net": res.depth[0, 0].numpy(), "tri": d_tri[0, 0].numpy(), "ok": ok[0, 0].numpy(),
                    "par": par[0, 0].numpy(), "gt": s["depth"].reshape(size[1], size[0]).numpy(),
                    "f": np.float64(0.5 * (float(K[0, 0, 0]) + float(K[0, 1, 1])))})
    cache.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(f, n=len(out), **{f"{i}_{k}": v for i, r in enumerate(out) for k, v in r.items()})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None)
    p.add_argument("--cache", default="out/fusion")
    p.add_argument("--limit", type=int, default=16)
    p.add_argument("--pose", default="true,own")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    model = fmnet.load(args.weights)
    cache = Path(args.cache)
    def med(v):
        v = [x for x in v if x is not None]
        return f"{statistics.median(v):.3f}" if v else "-"

    for pose in args.pose.split(","):
        data = {name: predictions(model, name, fmt, path, opts, size, args.limit, cache, pose)
                for name, role, fmt, path, opts, size in SETS}
        for stat in ("mean", "median"):
            print(f"\n## {pose} pose: median over samples of the {stat} L1-rel (LS-scaled) on the ground-truth pixels "
                  "(c, tau)\n")
            print("| set | role | n | " + " | ".join(f"{c:g}, {t:g}" for c, t in GRID) +
                  " | tri px: net | tri px: tri | net <= tri | tri share |")
            print("|---" * (len(GRID) + 7) + "|")
            for name, role, *_ in SETS:
                cols: dict = {g: [] for g in GRID}
                tn, tt, share = [], [], []
                for r in data[name]:
                    m = r["gt"] > 0
                    if m.sum() < 50:
                        continue
                    for g in GRID:
                        cols[g].append(l1_rel_scaled(fuse_triangulation(r["net"], r["tri"], r["ok"], r["par"], float(r["f"]), *g), r["gt"], m, stat))
                    b = m & r["ok"]
                    share.append(float(b.sum() / m.sum()))
                    tn.append(l1_rel_scaled(r["net"], r["gt"], b, stat))
                    tt.append(l1_rel_scaled(r["tri"], r["gt"], b, stat))
                wins = sum(1 for a, b in zip(tn, tt) if a is not None and b is not None and a <= b)
                print(f"| {name} | {role} | {len(tn)} | " + " | ".join(med(cols[g]) for g in GRID) +
                      f" | {med(tn)} | {med(tt)} | {wins} | {med(share)} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
