"""Benchmark: how accurate must the flow be for the pose, level by level, against how accurate the network's is.

On generated held-out scenes (exact ground-truth flow), per pose level (3, 2, 1: 1/8, 1/4, 1/2 of the input):

- the ground-truth flow averaged down to the level (pixels fully covered by valid flow), plus i.i.d. Gaussian
  noise of ``--noise`` full-resolution pixels, solved with ``fmgeo.pose_from_flow`` (8-point IRLS + 8 Sampson
  steps): the translation error a flow of that accuracy allows at that level;
- the network's own flow at the level: its end-point error against the averaged ground truth (full-resolution
  pixels) and the translation error of the same unweighted solve on it;
- the network's own translation error at the level (its pose head, learned confidences).

Command (one thread)::

    python bench/pose_levels.py --weights fmnet/weights/fmd_default.pt --scenes 24
"""

from __future__ import annotations

import argparse
import statistics

import torch
import torch.nn.functional as F

import fmgeo
import fmnet
from fmnet.data import make_dataset
from fmnet.pipeline.weights import load_model
from fmnet.train import parse_size

LEVELS = (3, 2, 1)


def _terr(t: torch.Tensor, T: torch.Tensor) -> float:
    return float(fmgeo.translation_error_deg(t.double().reshape(1, 3), T[None, :3, 3].double()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="weights file, training checkpoint or run folder (default: the shipped weights)")
    ap.add_argument("--scenes", type=int, default=24, help="held-out scenes (the first ones)")
    ap.add_argument("--size", default="192x160", type=parse_size, help="network size WxH (default: training size)")
    ap.add_argument("--noise", default="0.5,1,2,4", help="comma-separated noise std of the ground-truth flow (px)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    noises = [float(x) for x in args.noise.split(",")]
    net, _ = load_model(args.weights)  # a weights file, a training checkpoint or a run folder, as fmd eval
    ds = make_dataset("synthetic", None, num_views=2, size=args.size, seed=2000, preset="heldout", length=10000)
    g = torch.Generator().manual_seed(0)
    rows: dict[tuple, list[float]] = {}
    with torch.no_grad():
        for i in range(args.scenes):
            s = ds[i]
            T, K = s["T_tgt_src"][0], s["K"][None].double()
            gt, valid = s["flow"][:1].double(), s["flow_valid"][:1].double()
            out = net.flow_motion(s["source"][None], s["targets"][:1][None], K.float())
            for k, lv in enumerate(LEVELS):
                sc = 2 ** lv
                K_l = fmgeo.scale_intrinsics(K, 1 / sc, 1 / sc)
                cover = F.avg_pool2d(valid, sc)
                flow_l = F.avg_pool2d(gt * valid, sc) / cover.clamp_min(1e-6) / sc
                w = (cover > 0.99).double()
                for sd in noises:
                    noisy = flow_l + torch.randn(flow_l.shape, generator=g, dtype=torch.float64) * sd / sc
                    _, t = fmgeo.pose_from_flow(noisy, K_l, weights=w, refine_steps=8)
                    rows.setdefault((lv, "gt", sd), []).append(_terr(t[0], T))
                own = out["flows"][5 - lv][0, :1].double()
                rows.setdefault((lv, "epe"), []).append(float(((own - flow_l).norm(dim=1, keepdim=True) * w).sum()
                                                              / w.sum() * sc))
                _, t = fmgeo.pose_from_flow(own, K_l, weights=w, refine_steps=8)
                rows.setdefault((lv, "own_solve"), []).append(_terr(t[0], T))
                rows.setdefault((lv, "head"), []).append(_terr(out["translations"][k][0, 0], T))
    med = {k: statistics.median(v) for k, v in rows.items()}
    w, h = args.size
    print(f"weights: {args.weights or 'shipped'}; {args.scenes} held-out scenes at {w}x{h}; medians; translation "
          "errors in degrees, flow errors in full-resolution pixels")
    header = (["level (size)"] + [f"GT flow + {sd:g} px noise" for sd in noises] +
              ["network flow EPE", "solve on the network flow", "network pose head"])
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for lv in LEVELS:
        cells = [f"{lv} ({w >> lv}x{h >> lv})"] + [f"{med[(lv, 'gt', sd)]:.1f}" for sd in noises]
        cells += [f"{med[(lv, 'epe')]:.2f}", f"{med[(lv, 'own_solve')]:.1f}", f"{med[(lv, 'head')]:.1f}"]
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
