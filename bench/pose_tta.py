"""Test-time averaging of the network's own pose: the pair, the reversed pair and the mirrored pair (a negative result).

For each held-out real pair of the teacher split (at the frames' own size through ``predict``'s working size) the
script runs ``FMD.predict`` on (source, target), on (target, source) and inverts that pose, and on both images
mirrored left-right (``cx -> W - 1 - cx``, the pose mirrored back by ``diag(-1, 1, 1)``), then prints the median
own rotation / translation error (deg) of each and of their averages (rotations: the chordal mean; translations: the
mean unit vector).

Usage::

    OMP_NUM_THREADS=1 python bench/pose_tta.py [WEIGHTS]          # about 3 minutes on one core
"""

import logging
import sys

import numpy as np
import torch

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset

REAL = "../shared/data/real"
SETS = (("7scenes", (640, 480)), ("hololens", (540, 360)), ("kitti", (1241, 376)), ("tum_xyz", (640, 480)))
VARIANTS = ("pair", "reversed", "mirrored", "pair+reversed", "pair+mirrored", "all three")


def errors(R: np.ndarray, t: np.ndarray, T: torch.Tensor) -> tuple[float, float]:
    Rt, tt = torch.as_tensor(R)[None].double(), torch.as_tensor(t)[None].double()
    return (float(fmgeo.rotation_error_deg(Rt, T[:3, :3][None])), float(fmgeo.translation_error_deg(tt, T[:3, 3][None])))


def mean_rotation(Rs: list[np.ndarray]) -> np.ndarray:
    U, _, Vt = np.linalg.svd(sum(Rs))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(1)
    model = fmnet.load(argv[0] if argv else None)
    print("| set | pairs | " + " | ".join(VARIANTS) + " |")
    print("|---" * (len(VARIANTS) + 2) + "|")
    for name, size in SETS:
        ds = make_dataset("teacher", REAL, num_views=2, size=size, split="val", only=[name],
                          cache_dir="runs/teacher_cache", progress=False)
        rows: dict = {v: [] for v in VARIANTS}
        for i in range(len(ds)):
            s = ds[i]
            T, src, tgt, K = s["T_tgt_src"][0].double(), s["source"][None], s["targets"][None], s["K"][None]
            Km = K.clone()
            Km[0, 0, 2] = src.shape[-1] - 1 - K[0, 0, 2]
            with torch.no_grad():
                a = model.predict(src, tgt, K)
                b = model.predict(tgt[:, 0], src[:, None], K)
                c = model.predict(src.flip(-1), tgt.flip(-1), Km)
            Ra, ta = a.R[0, 0].double().numpy(), a.t[0, 0].double().numpy()
            Rb = b.R[0, 0].double().numpy()
            Rr, tr = Rb.T, unit(-Rb.T @ b.t[0, 0].double().numpy())
            F = np.diag([-1.0, 1.0, 1.0])
            Rm, tm = F @ c.R[0, 0].double().numpy() @ F, F @ c.t[0, 0].double().numpy()
            poses = {"pair": (Ra, ta), "reversed": (Rr, tr), "mirrored": (Rm, tm),
                     "pair+reversed": (mean_rotation([Ra, Rr]), unit(ta + tr)),
                     "pair+mirrored": (mean_rotation([Ra, Rm]), unit(ta + tm)),
                     "all three": (mean_rotation([Ra, Rr, Rm]), unit(ta + tr + tm))}
            for k, (R, t) in poses.items():
                rows[k].append(errors(R, t, T))
        cells = [f"{np.median(np.array(rows[k])[:, 0]):.2f} / {np.median(np.array(rows[k])[:, 1]):.1f}" for k in VARIANTS]
        print(f"| {name} | {len(ds)} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
