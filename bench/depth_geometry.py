"""Does the network's depth use the geometry? Two checks of the generalisation issue, given the true poses.

1. *Never worse than triangulating its own flow*: per sample, the network's depth (``predict`` with the true pose)
   and ``fmgeo.triangulate_depth`` of the network's own flow under the same pose, both scored (L1-rel after the
   optimal least-squares scale, DeMoN's protocol) on the pixels that the triangulation marks valid and that have
   ground truth.
2. *Metric in, metric out*: on pairs with metric ground-truth poses, the median of the network's depth over the
   median of the classic plane sweep's depth (``baselines.classic.plane_sweep_sgm``) under the same poses, on the
   pixels both cover (1 = the same scale), and the same for the ground truth.

Usage::

    python bench/depth_geometry.py --weights fmnet/weights/fmd_default.pt --format 7scenes \
        --data ../shared/data/real/7scenes_redkitchen --option gap=2 --option stride=10 --limit 8
    python bench/depth_geometry.py --format tum --data ../shared/data/real/tum_fr1_xyz_pairs --plane-sweep
"""

from __future__ import annotations

import argparse
import statistics
import sys

import torch

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset


def _l1_rel_scaled(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> float | None:
    p, g = pred[mask].double(), gt[mask].double()
    if p.numel() < 10:
        return None
    s = float((p * g).sum() / (p * p).sum().clamp_min(1e-12))
    return float(((s * p - g).abs() / g).mean())


def _parse_option(text: str):
    k, v = text.split("=", 1)
    for cast in (int, float):
        try:
            return k, cast(v)
        except ValueError:
            pass
    return k, {"true": True, "false": False}.get(v.lower(), v)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="FMD weights (default: the shipped ones)")
    p.add_argument("--format", required=True)
    p.add_argument("--data", default=None)
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--size", default="320x256")
    p.add_argument("--limit", type=int, default=8)
    p.add_argument("--plane-sweep", action="store_true", help="also the metric-scale check against the plane sweep")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.size.lower().split("x"))
    ds = make_dataset(args.format, args.data, num_views=2, size=(w, h), **dict(_parse_option(o) for o in args.option))
    model = fmnet.load(args.weights)
    rows = []
    for i in range(min(args.limit, len(ds))):
        s = ds[i]
        src, tgt, K, T = s["source"][None], s["targets"][None], s["K"][None], s["T_tgt_src"][None]
        gt = s["depth"][None]
        res = model.predict(src, tgt, K, T_tgt_src=T)
        d_tri, valid = fmgeo.triangulate_depth(res.flows[:, 0], K, T[:, 0, :3, :3], T[:, 0, :3, 3])
        m = valid & (gt > 0)
        row = {"net": _l1_rel_scaled(res.depth, gt, m), "tri": _l1_rel_scaled(d_tri, gt, m),
               "tri_share": float(m.float().sum() / (gt > 0).float().sum().clamp_min(1))}
        if args.plane_sweep:
            from baselines.classic.plane_sweep import plane_sweep_sgm

            ps = plane_sweep_sgm(s["source"], s["targets"], s["K"], T[0, :, :3, :3], T[0, :, :3, 3])[None, None]
            both = (ps > 0) & (res.depth > 0)
            if bool(both.any()):
                row["net_over_sweep"] = float(res.depth[both].median() / ps[both].median())
                g = both & (gt > 0)
                row["gt_over_sweep"] = float(gt[g].median() / ps[g].median()) if bool(g.any()) else None
        rows.append(row)
        print(f"sample {i}: " + ", ".join(f"{k}={v:.3f}" for k, v in row.items() if v is not None), flush=True)

    def med(k):
        v = [r[k] for r in rows if r.get(k) is not None]
        return statistics.median(v) if v else None

    wins = sum(1 for r in rows if r["net"] is not None and r["tri"] is not None and r["net"] <= r["tri"])
    n = sum(1 for r in rows if r["net"] is not None and r["tri"] is not None)
    print(f"\n{args.format} ({len(rows)} pairs at {w}x{h}, true poses; L1-rel on the pixels triangulation marks "
          "valid, LS-scaled)")
    print("| network | triangulated own flow | network <= triangulation | share of GT pixels | "
          "net / plane sweep (median) | GT / plane sweep (median) |")
    print("|---|---|---|---|---|---|")
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    print(f"| {fmt(med('net'))} | {fmt(med('tri'))} | {wins}/{n} | {fmt(med('tri_share'))} | "
          f"{fmt(med('net_over_sweep'))} | {fmt(med('gt_over_sweep'))} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
