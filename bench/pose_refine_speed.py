"""Benchmark: ``FMD.predict`` with ``pose_refine="tracks"`` (the default) against ``"none"``, in one process.

On a shared VM the speed of a process drifts by a third within minutes (docs/performance.md), which swamps a
10-30% difference measured across processes. Here one process alternates the two settings every round (the order
rotated), on the same inputs, and the table gives the medians and the median of the per-round ratios with their
quartiles. Inputs: the generated held-out scene of ``bench/predict_speed.py`` (seed 2000) at each ``--sizes``, and
a real 7-Scenes pair (frames 0 and 20 of ``../shared/data/real/7scenes_redkitchen``, 640x480) where present: real
frames have more corners than the generated textures.

Usage:
    python bench/pose_refine_speed.py --threads 2 --rounds 15
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real" / "7scenes_redkitchen"


def _inputs(sizes: list[tuple[int, int]]) -> list[tuple[str, dict]]:
    import numpy as np
    import torch

    from fmnet.data import make_dataset

    out = []
    for w, h in sizes:
        s = make_dataset("synthetic", num_views=2, size=(w, h), preset="heldout", seed=2000)[0]
        out.append((f"generated {w}x{h}", {"source": s["source"][None], "targets": s["targets"][None],
                                            "K": s["K"][None]}))
    a, b = REAL / "frame-000000.color.jpg", REAL / "frame-000020.color.jpg"
    if a.is_file() and b.is_file():
        from PIL import Image

        img = [torch.from_numpy(np.array(Image.open(p).convert("RGB"))).permute(2, 0, 1).float() / 255
               for p in (a, b)]
        K = torch.tensor([[[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]]])
        out.append(("7-Scenes 640x480", {"source": img[0][None], "targets": img[1][None, None], "K": K}))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--sizes", default="320x256,640x480", help="generated scenes' sizes WxH,WxH")
    args = p.parse_args()

    import torch

    import fmnet

    torch.set_num_threads(args.threads)
    model = fmnet.load()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",") if s]
    print(f"predict, one target, {args.threads} thread(s), {args.rounds} alternating rounds after a warm-up, "
          f"precision {model.default_precision!r}")
    print("| input | none ms | tracks ms | per-round ratio, median (quartiles) | track inliers |")
    print("|---|---:|---:|---|---:|")
    for name, x in _inputs(sizes):
        times: dict[str, list[float]] = {"none": [], "tracks": []}
        inl = None
        for r in range(args.rounds + 1):
            order = ("none", "tracks") if r % 2 == 0 else ("tracks", "none")
            for mode in order:
                t0 = time.perf_counter()
                res = model.predict(x["source"], x["targets"], x["K"], pose_refine=mode)
                dt = time.perf_counter() - t0
                if r > 0:
                    times[mode].append(dt)
                if mode == "tracks":
                    inl = int(res.track_inliers[0, 0])
        ratios = sorted(t / n for t, n in zip(times["tracks"], times["none"]))
        q = statistics.quantiles(ratios, n=4)
        print(f"| {name} | {statistics.median(times['none']) * 1e3:.0f} | {statistics.median(times['tracks']) * 1e3:.0f}"
              f" | {statistics.median(ratios):.2f} ({q[0]:.2f}-{q[2]:.2f}) | {inl} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
