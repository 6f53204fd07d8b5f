"""Benchmark: do the epipolar levels correct a wrong coarser pose, or follow it?

The flow-motion network solves a pose at level 3 from a window-searched flow, then samples the cost volumes of
levels 2 and 1 along the epipolar lines of that pose (``fmnet.flow_motion``). If the finer levels only follow the
lines they are given, the final pose is the level-3 pose and nothing downstream can repair it. This script measures
it per set (the first ``--pairs`` pairs, at the network's default size for each):

- the network's own translation error at each pose level (3, 2, 1);
- with ``--ransac``: the translation error of OpenCV's 5-point RANSAC (``cv2.findEssentialMat``, 1 px at the input
  size) on the dense level-3 flow, instead of the network's learned solve;
- the level-1 translation error when the network is given the true pose with its translation direction turned by
  ``--turn`` degrees (about a random axis perpendicular to it, seeded; the rotation left true) as the pose the
  epipolar levels sample along. A level that corrects the pose returns less than the turn; one that follows it
  returns the turn.

``--no-projection`` runs the same weights with ``FlowMotionConfig.project_flow = False`` (no projection of the
upsampled flow onto the epipolar lines), to see whether it is what makes the finer levels follow.

Command (one thread)::

    python bench/pose_lockin.py --weights fmnet/weights/fmd_default.pt --pairs 12
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import statistics

import cv2
import numpy as np
import torch

import fmgeo
import fmnet
from fmnet.data import make_dataset
from fmnet.pipeline.weights import load_model
from fmnet.train import parse_size

log = logging.getLogger("bench.pose_lockin")

SETS = {"heldout": ("synthetic", None, {"preset": "heldout", "seed": 2000, "length": 64}, (192, 160)),
        "7scenes": ("7scenes", "../shared/data/real/7scenes_redkitchen", {"gap": 2, "stride": 10}, (192, 160)),
        "kitti": ("kitti", "../shared/data/real/kitti_odometry_stretch", {"gap": 2, "stride": 4}, (320, 96))}


def turn_translation(t: torch.Tensor, deg: float, g: torch.Generator) -> torch.Tensor:
    """``t`` ``(3,)`` turned by ``deg`` degrees about a random axis perpendicular to it (its length kept)."""
    t = t.double()
    axis = torch.linalg.cross(t, torch.randn(3, generator=g, dtype=torch.float64))
    axis = axis / axis.norm()
    return fmgeo.axis_angle_to_matrix((axis * math.radians(deg))[None])[0] @ t


def ransac_translation(flow: torch.Tensor, K: torch.Tensor, scale: int) -> np.ndarray | None:
    """OpenCV 5-point RANSAC translation from a dense level flow ``(2, h, w)`` (pixels of the level)."""
    h, w = flow.shape[-2:]
    ys, xs = np.mgrid[0:h, 0:w]
    p1 = (np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64) + 0.5) * scale - 0.5
    p2 = p1 + flow.reshape(2, -1).T.double().numpy() * scale
    Kn = K.double().numpy()
    E, mask = cv2.findEssentialMat(p1, p2, Kn, cv2.RANSAC, 0.999, 1.0)
    if E is None:
        return None
    _, _, t, _ = cv2.recoverPose(E[:3], p1, p2, Kn, mask=mask)
    return t.ravel()


def level_errors(net: fmnet.FMD, sample: dict, turns: list[float], g: torch.Generator,
                 ransac: bool = False) -> tuple[list, list]:
    """Own translation errors at the pose levels (and of RANSAC on the level-3 flow), and the level-1 errors given
    the turned true translations."""
    src, tgt, K = sample["source"][None], sample["targets"][:1][None], sample["K"][None].float()
    T = sample["T_tgt_src"][0].double()
    t_gt = T[:3, 3][None]
    out = net.flow_motion(src, tgt, K)
    own = [float(fmgeo.translation_error_deg(t[0, :1].double(), t_gt)) for t in out["translations"]]
    if ransac:
        t_r = ransac_translation(out["flows"][2][0, 0], sample["K"], 8)
        own.append(180.0 if t_r is None else
                   float(fmgeo.translation_error_deg(torch.from_numpy(t_r)[None], t_gt)))
    given = []
    for deg in turns:
        t_k = turn_translation(T[:3, 3], deg, g)
        o = net.flow_motion(src, tgt, K, pose_known=torch.ones(1, 1, dtype=torch.bool),
                            R_known=T[:3, :3].float()[None, None], t_known=t_k.float()[None, None])
        given.append(float(fmgeo.translation_error_deg(o["translations"][-1][0, :1].double(), t_gt)))
    return own, given


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="weights file, training checkpoint or run folder (default: the shipped weights)")
    ap.add_argument("--pairs", type=int, default=12, help="pairs per set (the first ones)")
    ap.add_argument("--sets", default="heldout,7scenes,kitti", help=f"comma-separated, of {', '.join(SETS)}")
    ap.add_argument("--turn", default="5,10,20,40", help="comma-separated turns of the given translation (deg)")
    ap.add_argument("--size", action="append", default=[], metavar="SET=WxH",
                    help="network size of a set instead of its default (repeatable)")
    ap.add_argument("--ransac", action="store_true", help="also OpenCV RANSAC on the level-3 flow")
    ap.add_argument("--no-projection", action="store_true",
                    help="the same weights with flow.project_flow = False (no projection onto the epipolar lines)")
    ap.add_argument("--quiet", action="store_true", help="only the table")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    turns = [float(x) for x in args.turn.split(",")] if args.turn else []
    sizes = {}
    for item in args.size:
        key, _, value = item.partition("=")
        sizes[key] = parse_size(value)
    net, _ = load_model(args.weights)  # a weights file, a training checkpoint or a run folder, as fmd eval
    if args.no_projection:
        free = fmnet.FMD(net.config.replace(flow=dataclasses.replace(net.config.flow, project_flow=False)))
        free.load_state_dict(net.state_dict(), strict=True)  # parameter-free: the same tensors
        net = free.eval()
    g = torch.Generator().manual_seed(0)
    print(f"weights: {args.weights or 'shipped'}; median translation error (deg) over the pairs"
          + ("; projection onto the epipolar lines switched off" if args.no_projection else ""))
    header = (["set", "size", "pairs", "own, level 3 / 2 / 1"] + (["RANSAC on the level-3 flow"] if args.ransac else [])
              + [f"level 1 given the true t turned {d:g}" for d in turns])
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name in args.sets.split(","):
        if name not in SETS:
            raise SystemExit(f"unknown set {name!r}: expected one of {', '.join(SETS)}")
        fmt, path, options, size = SETS[name]
        size = sizes.get(name, size)
        ds = make_dataset(fmt, path, num_views=2, size=size, **options)
        owns, givens = [], []
        with torch.no_grad():
            for i in range(min(len(ds), args.pairs)):
                own, given = level_errors(net, ds[i], turns, g, args.ransac)
                owns.append(own)
                givens.append(given)
                log.info("%s %d: own %s, given %s", name, i, [round(x, 1) for x in own], [round(x, 1) for x in given])
        med = [statistics.median(c) for c in zip(*owns)]
        gmed = [statistics.median(c) for c in zip(*givens)]
        cells = [name, f"{size[0]}x{size[1]}", str(len(owns)), " / ".join(f"{x:.1f}" for x in med[:3])]
        cells += [f"{x:.1f}" for x in med[3:]]
        print("| " + " | ".join(cells + [f"{x:.1f}" for x in gmed]) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
