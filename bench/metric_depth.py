"""Metric depth given the true (metric) poses: the network's own scale against the scale of its triangulated flow.

For each sample, ``FMD.predict(..., T_tgt_src=true poses, depth_scale=MODE)`` and the median over valid pixels of
``log(depth / ground truth)``; the table gives the median over samples of its absolute value, per set and mode
(0 = metric). Sets: 12 held-out generated scenes (seed 2000), the 7-Scenes sample (gap 2, stride 10), the TUM pairs.

Usage: ``.venv/bin/python bench/metric_depth.py [--weights W]`` (one thread, about two minutes; needs
../shared/data/real).
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

import fmnet
from fmnet.data import make_dataset

REAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "real")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    m = fmnet.load(args.weights) if args.weights else fmnet.load()
    sets = {"held-out generated": make_dataset("synthetic", size=(320, 256), length=12, seed=2000, preset="heldout"),
            "7-Scenes": make_dataset("7scenes", f"{REAL}/7scenes_redkitchen", size=(320, 256), gap=2, stride=10),
            "TUM pairs": make_dataset("tum", f"{REAL}/tum_fr1_xyz_pairs", size=(320, 256))}
    print('| set | samples | `depth_scale="network"` | `"triangulation"` (default) |\n|---|---|---|---|')
    for name, ds in sets.items():
        out = {"network": [], "triangulation": []}
        for i in range(len(ds)):
            s = ds[i]
            for mode in out:
                with torch.no_grad():
                    g = m.predict(s["source"][None], s["targets"][None], s["K"][None], T_tgt_src=s["T_tgt_src"][None],
                                  depth_scale=mode)
                d = s["depth"][0]
                ok = (d > 0) & g.valid[0, 0]
                if ok.sum() > 100:
                    out[mode].append(abs(float(torch.log(g.depth[0, 0][ok] / d[ok]).median())))
        print(f"| {name} | {len(out['network'])} | {np.median(out['network']):.3f} | "
              f"{np.median(out['triangulation']):.3f} |")


if __name__ == "__main__":
    main()
