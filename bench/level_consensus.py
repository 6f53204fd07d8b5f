"""Benchmark: is the pose decided badly by the flow or by its solve? Level by level, on real pairs.

For each pair (``fmnet.data.make_dataset(FORMAT, DATA, gap=2)``, every ``--every``-th, at ``--size``; the network at
that size, ``working_size=None``) it prints the median translation error (deg) of:

- the network's own pose at each pose level (3, 2, 1: its pose heads, learned confidences + weighted 8-point,
  IRLS and Sampson steps) and its final pose;
- a sampled consensus on the same level's flow alone: OpenCV's MAGSAC++ essential matrix over every pixel of the
  level (threshold ``--threshold`` px of the level) and ``cv2.recoverPose``, for levels 5..1: what the flow holds;
- the final pose when the level-3 pose head's answer is replaced by that consensus where the consensus has more
  inliers (Sampson distance under the threshold, every pixel counted alike; more than ``--ratio`` times), the finer
  levels then searching along it.

Commands (one thread)::

    python bench/level_consensus.py --format kitti --data ../shared/data/real/kitti_odometry_stretch --size 512x160
    python bench/level_consensus.py --format 7scenes --data ../shared/data/real/7scenes_redkitchen --size 320x256
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import torch

import fmgeo
from fmnet.data import make_dataset
from fmnet.padding import InputPadder
from fmnet.pipeline.weights import load_model
from fmnet.train import parse_size


def _terr(t, t_gt) -> float:
    return float(fmgeo.translation_error_deg(torch.as_tensor(np.asarray(t, np.float64)).reshape(1, 3),
                                             torch.as_tensor(np.asarray(t_gt, np.float64)).reshape(1, 3)))


def _pixels(flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h, w = flow.shape[1:]
    ys, xs = np.mgrid[0:h, 0:w]
    p1 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    return p1, p1 + flow[:, ys.ravel(), xs.ravel()].T


def _consensus(flow: np.ndarray, K: np.ndarray, threshold: float):
    """MAGSAC++ pose ``(R, t)`` of a ``(2, h, w)`` flow with ``K`` of its pixels, or None."""
    import cv2

    p1, p2 = _pixels(flow)
    E, inl = cv2.findEssentialMat(p1, p2, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=threshold)
    if E is None:
        return None
    _, R, t, _ = cv2.recoverPose(E[:3], p1, p2, K, mask=inl)
    return R, t.ravel()


def _inliers(flow: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, threshold: float) -> int:
    p1, p2 = _pixels(flow)
    Ki = np.linalg.inv(K)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = Ki.T @ tx @ R @ Ki
    h1, h2 = np.c_[p1, np.ones(len(p1))], np.c_[p2, np.ones(len(p2))]
    Fx1, Ftx2 = h1 @ F.T, h2 @ F
    d = (h2 * Fx1).sum(1) ** 2 / np.maximum(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2, 1e-12)
    return int((d < threshold ** 2).sum())


def _substitute(head, threshold: float, ratio: float = 1.0):
    """Wrap a pose head: its pose replaced by the flow's consensus where that has more than ``ratio`` times its
    inliers."""
    orig = head.forward

    def forward(features, flow, K):
        r, t, R, w = orig(features, flow, K)
        R, t = R.clone(), t.clone()
        for m in range(flow.shape[0]):
            f, Kn = flow[m].double().numpy(), K[m].double().numpy()
            c = _consensus(f, Kn, threshold)
            if c is not None and _inliers(f, Kn, *c, threshold) > ratio * _inliers(
                    f, Kn, R[m].double().numpy(), t[m].double().numpy(), threshold):
                R[m], t[m] = torch.from_numpy(c[0]).to(R.dtype), torch.from_numpy(c[1]).to(t.dtype)
        return fmgeo.matrix_to_axis_angle(R), t, R, w

    head.forward = forward


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="weights (default: the shipped ones)")
    ap.add_argument("--format", required=True, help="fmnet.data loader (kitti, 7scenes, ...)")
    ap.add_argument("--data", required=True, help="dataset folder")
    ap.add_argument("--size", default="320x256", type=parse_size, help="network size WxH (default 320x256)")
    ap.add_argument("--every", type=int, default=3, help="every n-th pair (default 3)")
    ap.add_argument("--threshold", type=float, default=0.5, help="consensus threshold, px of the level (0.5)")
    ap.add_argument("--ratio", type=float, default=1.0,
                    help="substitute where the consensus has more than RATIO times the head's inliers (1.0)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, _ = load_model(args.weights)
    options = {"gap": 2, **({"camera": 0} if args.format == "kitti" else {})}
    ds = make_dataset(args.format, args.data, num_views=2, size=args.size, **options)
    idx = list(range(0, len(ds), args.every))
    heads: dict[int, list[float]] = {}
    levels: dict[int, list[float]] = {}
    final: list[float] = []
    for i in idx:
        s = ds[i]
        src, tgt, K = s["source"][None], s["targets"][None], s["K"][None]
        t_gt = s["T_tgt_src"][0, :3, 3].numpy()
        pad = InputPadder(*src.shape[-2:], 32)
        with torch.no_grad():
            out = model._forward(pad.pad(src), pad.pad(tgt), K, None, None, None, "all")
        final.append(_terr(out["t"][0, 0].numpy(), t_gt))
        for lv, t in zip((3, 2, 1), out["translations"]):
            heads.setdefault(lv, []).append(_terr(t[0, 0].numpy(), t_gt))
        Hp, Wp = pad.padded_size
        for lv, f in zip((5, 4, 3, 2, 1), out["flows"]):
            f = f[0, 0].double().numpy()
            K_l = fmgeo.scale_intrinsics(K.double(), f.shape[2] / Wp, f.shape[1] / Hp)[0].numpy()
            c = _consensus(f, K_l, args.threshold)
            levels.setdefault(lv, []).append(180.0 if c is None else _terr(c[1], t_gt))
    _substitute(model.flow_motion.pose_heads["3"], args.threshold, args.ratio)
    substituted = []
    for i in idx:
        s = ds[i]
        with torch.no_grad():
            r = model.predict(s["source"][None], s["targets"][None], s["K"][None], working_size=None)
        substituted.append(_terr(r.t[0, 0].numpy(), s["T_tgt_src"][0, :3, 3].numpy()))
    med = statistics.median
    print(f"{args.format} at {args.size[0]}x{args.size[1]}, {len(idx)} pairs, median translation error (deg)\n")
    print("| what | level 5 | level 4 | level 3 | level 2 | level 1 | final |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    print("| network pose heads | - | - | " + " | ".join(f"{med(heads[lv]):.1f}" for lv in (3, 2, 1))
          + f" | {med(final):.1f} |")
    print("| MAGSAC++ on the level's flow | " + " | ".join(f"{med(levels[lv]):.1f}" for lv in (5, 4, 3, 2, 1))
          + " | - |")
    print(f"| level 3 replaced by the consensus where it has more than {args.ratio:g}x the inliers | - | - | - | - | - "
          f"| {med(substituted):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
