"""Does a smaller working size bring wide-baseline pairs into the network's search range? (a negative result)

``FMD.predict``'s search ranges are a share of the image, so shrinking the images shrinks the motion in pixels.
For 7-Scenes redkitchen pairs ``gap`` listed frames apart (every 10th video frame; 640x480 in, one target), this
prints the median own rotation / translation error (degrees) and the median ``overlap`` at several working sizes.

Usage::

    OMP_NUM_THREADS=1 python bench/wide_baseline_sizes.py [--weights W] [--gaps 2,6,10,20]   # about 2 minutes
"""

from __future__ import annotations

import argparse
import logging
import sys

import numpy as np
import torch

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset

SIZES = ((320, 256), (256, 192), (192, 160), (160, 128))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None)
    p.add_argument("--data", default="../shared/data/real/7scenes_redkitchen")
    p.add_argument("--gaps", default="2,6,10,20")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(args.threads)
    model = fmnet.load(args.weights)
    print("| gap | pairs | working size | rotation (deg) | translation (deg) | overlap |")
    print("|---|---|---|---|---|---|")
    for gap in (int(g) for g in args.gaps.split(",")):
        ds = make_dataset("7scenes", args.data, num_views=2, size=(640, 480), gap=gap, stride=10)
        rows: dict = {ws: [] for ws in SIZES}
        for i in range(len(ds)):
            s = ds[i]
            T = s["T_tgt_src"][None].double()
            for ws in SIZES:
                with torch.no_grad():
                    r = model.predict(s["source"][None], s["targets"][None], s["K"][None], working_size=ws)
                rows[ws].append((float(fmgeo.rotation_error_deg(r.R[0, :1].double(), T[:, 0, :3, :3])),
                                 float(fmgeo.translation_error_deg(r.t[0, :1].double(), T[:, 0, :3, 3])),
                                 float(r.overlap[0, 0])))
        for ws, v in rows.items():
            a = np.array(v)
            print(f"| {gap} | {len(v)} | {ws[0]}x{ws[1]} | {np.median(a[:, 0]):.2f} | {np.median(a[:, 1]):.1f} | "
                  f"{np.median(a[:, 2]):.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
