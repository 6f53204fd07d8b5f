"""``torch.compile`` of parts of ``FMD.predict`` against eager (a negative result, kept as a record).

Variants (``--variant``): ``eager``; ``pose``: ``torch.compile`` (inductor, ``dynamic=False``) of the essential
solve (``fmgeo.essential._pose_cf``: 8-point, IRLS, cheirality, Sampson steps) when no gradient is recorded;
``flow_motion``: ``torch.compile`` of the whole flow-motion network. One process per call, the shipped network, a
generated held-out scene at 320x256 (seed 2000, the scene of ``bench/predict_speed.py``), the default precision.

Prints the first call's wall time (the compilation; inductor's on-disk cache makes a second process faster), the
median wall and process-CPU time of ``--rounds`` later calls, and the outputs' agreement with eager on the same
inputs: the rotation and translation angles between the two poses (deg) and the median ``|log(depth /
depth_eager)|``.

Usage::

    python bench/compile_predict.py --variant eager --threads 1
    python bench/compile_predict.py --variant pose --threads 1        # about 1.5 minutes of compilation
    python bench/compile_predict.py --variant flow_motion --threads 1 # about 13 minutes of compilation
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

import fmgeo
import fmgeo.essential
import fmnet
from fmnet.data.factory import make_dataset


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--variant", default="eager", choices=("eager", "pose", "flow_motion"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=8)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    s = make_dataset("synthetic", num_views=2, size=(320, 256), preset="heldout", seed=2000)[0]
    src, tgt, K = s["source"][None], s["targets"][None], s["K"][None]
    model = fmnet.load()

    def run() -> fmnet.FMDResult:
        with torch.no_grad():
            return model.predict(src, tgt, K)

    ref = run()
    if args.variant == "pose":
        eager = fmgeo.essential._pose_cf
        compiled = torch.compile(eager, dynamic=False)
        fmgeo.essential._pose_cf = (  # type: ignore[assignment]
            lambda *a, **k: eager(*a, **k) if torch.is_grad_enabled() else compiled(*a, **k))
    elif args.variant == "flow_motion":
        model.flow_motion = torch.compile(model.flow_motion, dynamic=False)  # type: ignore[assignment]
    t0 = time.perf_counter()
    out = run()
    first = time.perf_counter() - t0
    wall, cpu = [], []
    for _ in range(args.rounds):
        t0, c0 = time.perf_counter(), time.process_time()
        out = run()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    rot = fmgeo.rotation_error_deg(out.R[0].double(), ref.R[0].double()).max().item()
    trans = fmgeo.translation_error_deg(out.t[0].double(), ref.t[0].double()).max().item()
    ok = (out.depth > 0) & (ref.depth > 0)
    logd = (out.depth[ok] / ref.depth[ok]).log().abs().median().item()
    print(f"| {args.variant} | {args.threads} | {first:.1f} | {1000 * statistics.median(wall):.0f} | "
          f"{1000 * statistics.median(cpu):.0f} | {rot:.3g} / {trans:.3g} | {logd:.3g} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
