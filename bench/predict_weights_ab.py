"""Benchmark: ``FMD.predict`` of two weights files in one process, alternating, on the same inputs.

For networks whose configs differ in settings with parameters (e.g. a wider epipolar search, ``model.v_max``), which
``bench/predict_speed.py``'s parameter-free variants cannot express. As ``bench/predict_ab.py`` does for code, the two
files take turns in one process (the order swapped every round), so the VM's drift between processes and minutes
falls on both; the table gives the median wall time of each and the median (quartiles) of the per-round ratios.
The inputs are a generated held-out scene (seed 2000) at ``--size``, one target.

Usage::

    python bench/predict_weights_ab.py fmnet/weights/fmd_default.pt runs/run42.pt --threads 2 --rounds 30
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from fmnet.data.factory import make_dataset
from fmnet.model import load_any_model


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", help="reference weights")
    p.add_argument("b", help="weights timed against it")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--size", default="320x256", help="WxH (default 320x256)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    W, H = (int(v) for v in args.size.split("x"))
    s = make_dataset("synthetic", num_views=2, size=(W, H), preset="heldout", seed=2000, length=1)[0]
    src, tgt, K = s["source"][None], s["targets"][None], s["K"][None]
    models = [load_any_model(args.a).eval(), load_any_model(args.b).eval()]
    for m in models:  # warm-up
        m.predict(src, tgt, K)
    times: list[list[float]] = [[], []]
    with torch.no_grad():
        for r in range(args.rounds):
            for i in ((0, 1) if r % 2 == 0 else (1, 0)):
                t0 = time.perf_counter()
                models[i].predict(src, tgt, K)
                times[i].append(time.perf_counter() - t0)
    ratios = sorted(b / a for a, b in zip(*times))
    q = statistics.quantiles(ratios, n=4)
    print(f"| threads | {args.a} ms | {args.b} ms | per-round ratio b/a, median (quartiles) | rounds |")
    print("|---|---:|---:|---|---:|")
    print(f"| {args.threads} | {1e3 * statistics.median(times[0]):.0f} | {1e3 * statistics.median(times[1]):.0f} | "
          f"{statistics.median(ratios):.3f} ({q[0]:.3f}-{q[2]:.3f}) | {args.rounds} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
