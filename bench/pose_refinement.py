"""What the Gauss-Newton Sampson refinement after the 8-point buys (``fmgeo.refine_pose_sampson``).

Part 1: ground-truth flow of held-out generated scenes at level 1 of 192x160 (96x80, valid pixels only) plus
Gaussian noise of 0.5 / 1 / 2 px, solved by ``fmgeo.pose_from_flow`` with 0 and 8 refinement steps.
Part 2 (``--weights``): the network's own pose with ``flow.pose_refine_steps`` 0 and 8 on the same weights, on 16
held-out generated scenes and the 7-Scenes sample at 320x256.

Usage::

    python bench/pose_refinement.py --weights runs/run4_export/fmd_default.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import torch

import fmgeo
import fmnet
from fmnet.checkpoint import read_checkpoint
from fmnet.data.factory import make_dataset
from fmnet.evaluate import FMDMethod, evaluate


def _median(v):
    return float(torch.tensor(v).median())


def part1(n: int) -> None:
    ds = make_dataset("synthetic", None, 2, (192, 160), preset="heldout", seed=2000, length=n)
    g = torch.Generator().manual_seed(0)
    items = [ds[i] for i in range(n)]
    print(f"GT flow + noise, {n} held-out scenes at 96x80: median rotation / translation error (deg)")
    print("| noise (px) | 8-point | 8-point + 8 Gauss-Newton steps |")
    print("|---|---|---|")
    for noise in (0.5, 1.0, 2.0):
        res = {0: ([], []), 8: ([], [])}
        for s in items:
            K1 = fmgeo.scale_intrinsics(s["K"][None], 0.5, 0.5)
            T = s["T_tgt_src"][0]
            fl = torch.nn.functional.avg_pool2d(s["flow"], 2) / 2
            v = (torch.nn.functional.avg_pool2d(s["flow_valid"], 2) > 0.99).float()
            fl = fl + noise * torch.randn(fl.shape, generator=g)
            for steps in res:
                R, t = fmgeo.pose_from_flow(fl, K1, v, iterations=5, sigma_px=0.5, refine_steps=steps)
                res[steps][0].append(fmgeo.rotation_error_deg(R, T[None, :3, :3]).item())
                res[steps][1].append(fmgeo.translation_error_deg(t, T[None, :3, 3]).item())
        cells = [f"{_median(a):.2f} / {_median(b):.2f}" for a, b in res.values()]
        print(f"| {noise} | {cells[0]} | {cells[1]} |")


def part2(weights: str, n: int) -> None:
    ck = read_checkpoint(weights)

    def build(steps: int) -> fmnet.FMD:
        c = fmnet.FMDConfig.from_dict(ck["config"])
        c = c.replace(flow=dataclasses.replace(c.flow, pose_refine_steps=steps))
        m = fmnet.FMD(c)
        m.load_state_dict({k: v.float() for k, v in ck["state_dict"].items()}, strict=True)
        return m.eval()

    sets = {"heldout": make_dataset("synthetic", None, 2, (320, 256), preset="heldout", seed=2000, length=n),
            "7scenes": make_dataset("7scenes", "../shared/data/real/7scenes_redkitchen", 2, (320, 256), gap=2,
                                    stride=10)}
    print(f"\nThe network's own pose ({weights}), 320x256, medians (L1-rel: mean)")
    print("| set | samples | refine steps | rot (deg) | trans (deg) | EPE (px) | L1-rel |")
    print("|---|---|---|---|---|---|---|")
    for name, ds in sets.items():
        items = [ds[i] for i in range(min(len(ds), n))]
        for steps in (0, 8):
            (e,) = evaluate({"fmd": FMDMethod(build(steps))}, items, progress=False)["fmd"].values()
            print(f"| {name} | {len(items)} | {steps} | {e['rot_deg']['median']:.2f} | {e['trans_deg']['median']:.2f} | "
                  f"{e['epe']['median']:.2f} | {e['l1_rel']['mean']:.3f} |", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None)
    p.add_argument("--samples", type=int, default=16)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    part1(args.samples)
    if args.weights:
        part2(args.weights, args.samples)
    return 0


if __name__ == "__main__":
    sys.exit(main())
