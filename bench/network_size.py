"""Depth and pose against the network's input size, on pairs at their own resolution: the default size's evidence.

For each pair (loaded at the images' own size), the network runs at each ``--sizes`` entry (sides multiples of
32, the images' aspect, ``fmnet.io.default_size`` of that pixel count) twice: with the true poses (``fmd infer
--poses FILE``: depth only, metric) and with its own (``--poses network``). Its depth is brought back to the
images' resolution (``fmnet.io.upsample_prediction``) and scored there against the ground truth on the valid
pixels: abs-rel of the metric depth (true poses, no rescaling), and DeMoN's L1-rel after least-squares scaling;
pose errors of its own pose. Prints one table per dataset (medians over pairs) and the time per pair.

    python bench/network_size.py --format 7scenes --data ../shared/data/real/7scenes_redkitchen \\
        --option gap=2 --option stride=10 --image-size 640x480 --limit 8
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--format", required=True)
    p.add_argument("--data", default=None)
    p.add_argument("--image-size", default="640x480", help="the pairs' own size (WxH)")
    p.add_argument("--pixels", default="192x160,256x192,320x256,448x352,640x480",
                   help="network pixel counts to try, as WxH areas (the aspect is the images')")
    p.add_argument("--limit", type=int, default=8)
    p.add_argument("--option", action="append", default=[])
    p.add_argument("--weights", default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)

    import fmgeo
    from fmnet.cli._evalcommon import parse_options
    from fmnet.data import make_dataset
    from fmnet.io import default_size, parse_size, upsample_prediction
    from fmnet.model import load_any_model
    from fmnet.pipeline import predict_views

    model = load_any_model(args.weights)
    W, H = parse_size(args.image_size)
    ds = make_dataset(args.format, args.data, num_views=2, size=(W, H), **parse_options(args.option))
    n = min(args.limit, len(ds))
    samples = [ds[i] for i in range(n)]
    sizes = []
    for a in args.pixels.split(","):
        w, h = parse_size(a)
        s = default_size(W, H, pixels=w * h)
        if s not in sizes:
            sizes.append(s)
    rows = []
    for size in sizes:
        sx, sy = size[0] / W, size[1] / H
        metric, rel_gt, rel_own, rot, trans, secs = [], [], [], [], [], []
        for s in samples:
            K = s["K"].double()
            K_net = fmgeo.scale_intrinsics(K, sx, sy)
            src = torch.nn.functional.interpolate(s["source"][None], size=size[::-1], mode="area")[0]
            tgt = torch.nn.functional.interpolate(s["targets"], size=size[::-1], mode="area")
            gt = s["depth"][0].double()
            ok = gt > 0
            T = s["T_tgt_src"].double()
            t0 = time.perf_counter()
            d_gt, f_gt, _ = predict_views(model, src, tgt, K_net, T_known=T, baseline=float(T[0, :3, 3].norm()))
            secs.append(time.perf_counter() - t0)
            d_own, f_own, T_own = predict_views(model, src, tgt, K_net)
            for d, fl, out in ((d_gt, f_gt, "gt"), (d_own, f_own, "own")):
                d_full, _, v = upsample_prediction(d, fl, None, (W, H))
                d_full = d_full[0].double()
                m = ok & (d_full > 0)
                if int(m.sum()) < 100:
                    continue
                if out == "gt":
                    metric.append(float(((d_full[m] - gt[m]).abs() / gt[m]).mean()))
                    rel = fmgeo.depth_metrics(d_full[None, None], gt[None, None])
                    rel_gt.append(float(rel["l1_rel"][0]))
                else:
                    rel = fmgeo.depth_metrics(d_full[None, None], gt[None, None])
                    rel_own.append(float(rel["l1_rel"][0]))
            rot.append(float(fmgeo.rotation_error_deg(T_own[:1, :3, :3], T[:1, :3, :3])[0]))
            trans.append(float(fmgeo.translation_error_deg(T_own[:1, :3, 3], T[:1, :3, 3])[0]))
        med = lambda x: statistics.median(x) if x else float("nan")  # noqa: E731
        rows.append((f"{size[0]}x{size[1]}", med(metric), med(rel_gt), med(rel_own), med(rot), med(trans),
                     med(secs)))
    print(f"{args.format} {args.data or ''}: {n} pairs at {W}x{H}, medians over pairs")
    print("| network size | true pose: abs-rel (metric) | true pose: L1-rel (scaled) | own pose: L1-rel (scaled) "
          "| own rot (deg) | own trans (deg) | s per predict |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:.3f} | {r[2]:.3f} | {r[3]:.3f} | {r[4]:.2f} | {r[5]:.1f} | {r[6]:.2f} |")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
