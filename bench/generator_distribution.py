"""What the generator presets produce: depth/baseline ratio, field of view, rotation, flow magnitude, by motion.

Prints, for each preset (``default``, ``wide`` = the training distribution of the generalisation work, ``heldout``
= its validation configuration), the 10th / 50th / 90th percentiles over samples of: the median depth divided by
the translation length, the horizontal field of view, the rotation angle, the median flow magnitude in pixels, and
the share of each motion kind and scene kind.

Usage::

    python bench/generator_distribution.py --samples 60 --size 320x256
"""

from __future__ import annotations

import argparse
import collections
import math
import sys

import numpy as np
import torch

from fmnet.data.synthetic import SyntheticDataset


def _stats(preset: str, n: int, size: tuple[int, int], seed: int) -> dict:
    ds = SyntheticDataset(length=n, size=size, seed=seed, preset=preset)
    gen = ds.generator
    out = collections.defaultdict(list)
    motions, kinds = collections.Counter(), collections.Counter()
    for i in range(n):
        fr = gen.frames(ds.scene_seed(i))
        s = ds[i]
        d = s["depth"][s["depth"] > 0]
        T = s["T_tgt_src"][0]
        out["ratio"].append(float(d.median() / T[:3, 3].norm().clamp_min(1e-9)))
        out["fov"].append(math.degrees(2 * math.atan(size[0] / 2 / float(s["K"][0, 0]))))
        cos = float(((torch.trace(T[:3, :3]) - 1) / 2).clamp(-1, 1))
        out["rot"].append(math.degrees(math.acos(cos)))
        v = s["flow_valid"][0, 0] > 0
        out["flow"].append(float(s["flow"][0].norm(dim=0)[v].median()) if v.any() else 0.0)
        motions.update(fr.motions)
        kinds[fr.kind] += 1
    return {"pct": {k: np.percentile(v, [10, 50, 90]) for k, v in out.items()}, "motions": motions, "kinds": kinds}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=60)
    p.add_argument("--size", default="320x256")
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--presets", default="default,wide,heldout")
    args = p.parse_args(argv)
    w, h = (int(x) for x in args.size.lower().split("x"))
    torch.set_num_threads(1)
    print(f"Generator distributions, {args.samples} samples per preset at {w}x{h} (seed {args.seed}); "
          "percentiles 10 / 50 / 90 over samples")
    print("| preset | depth / baseline | fov (deg) | rotation (deg) | median flow (px) | motions | scene kinds |")
    print("|---|---|---|---|---|---|---|")
    for preset in args.presets.split(","):
        st = _stats(preset, args.samples, (w, h), args.seed)
        pct = st["pct"]
        cell = lambda k: " / ".join(f"{x:.3g}" for x in pct[k])  # noqa: E731
        mot = ", ".join(f"{k} {v}" for k, v in sorted(st["motions"].items()))
        kin = ", ".join(f"{k} {v}" for k, v in sorted(st["kinds"].items()))
        print(f"| {preset} | {cell('ratio')} | {cell('fov')} | {cell('rot')} | {cell('flow')} | {mot} | {kin} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
