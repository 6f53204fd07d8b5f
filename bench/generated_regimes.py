"""Where the own translation fails on the generated held-out configuration: by the scene's translational parallax.

For each sample of a paired record (``bench/eval_paired.sh``: ``out/paired/TAG/SET.jsonl``, own-pose errors per
scene), the script regenerates the scene (the same preset, seed and length) and computes from its ground truth:

- the **translational parallax**: the median over the source's pixels of ``|pi(K (R X + t)) - pi(K R X)|``, the
  part of the true flow that the translation makes (px), the signal a translation estimate rests on;
- the **flow magnitude**: the median of the true flow's length (px);
- the **rotation's flow error**: ``f * (rotation error in rad)``, the flow error the estimated rotation alone
  makes at the image centre (px, ``f`` the mean focal length).

It prints the scenes in three bins of parallax (< 4 px, 4-20 px, > 20 px) with the median own translation and
rotation error, the flow end-point error of the record, the rotation's flow error, and how many translation errors
exceed 90 deg (a random direction: half); then the same medians by the generator's scene kind. With ``--flags`` it also runs ``FMD.predict`` (fp32, the shipped weights or
``--weights``) on each scene and counts the scenes whose ``translation_observable`` is False (predict says its
translation is not to be trusted) and their translation errors.

Usage::

    python bench/generated_regimes.py out/paired/orient/heldout64.jsonl --seed 2000 --length 64
    python bench/generated_regimes.py out/paired/orient/heldout64.jsonl --seed 2000 --flags   # about 1 minute more
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys

import torch

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset

BINS = ((0.0, 4.0), (4.0, 20.0), (20.0, math.inf))


def parallax_and_flow(s: dict) -> tuple[float, float]:
    """Median translational parallax and median true flow length (px) of a sample's source."""
    T, K, d = s["T_tgt_src"][:1].double(), s["K"][None].double(), s["depth"][None].double()
    R, t = T[:, :3, :3], T[:, :3, 3]
    full, ok = fmgeo.rigid_flow(d, K, R, t, return_valid=True)
    rot, ok_rot = fmgeo.rigid_flow(d, K, R, torch.zeros_like(t), return_valid=True)
    ok = (ok & ok_rot)[0, 0]
    return (full - rot)[0].norm(dim=0)[ok].median().item(), full[0].norm(dim=0)[ok].median().item()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("record", help="a paired record of the generated held-out configuration (jsonl)")
    p.add_argument("--seed", type=int, default=2000)
    p.add_argument("--length", type=int, default=64)
    p.add_argument("--preset", default="heldout")
    p.add_argument("--flags", action="store_true", help="also count predict's translation_observable = False")
    p.add_argument("--weights", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    ds = make_dataset("synthetic", num_views=2, size=(320, 256), preset=args.preset, seed=args.seed,
                      length=args.length)
    rows = []
    model = (fmnet.load(args.weights) if args.weights else fmnet.load()) if args.flags else None
    with open(args.record) as f:
        for line in f:
            r = json.loads(line)
            if r.get("failed"):
                continue
            s = ds[r["index"]]
            par, flow = parallax_and_flow(s)
            focal = float(s["K"][0, 0] + s["K"][1, 1]) / 2
            val = r["values"]
            kind = ds.generator.frames(ds.scene_seed(r["index"])).kind
            rows.append({"kind": kind, "trans": val["trans_deg"][0], "rot": val["rot_deg"][0], "epe": val["epe"][0],
                         "parallax": par, "flow": flow, "rot_px": focal * math.radians(val["rot_deg"][0])})
            if model is not None:
                with torch.no_grad():
                    out = model.predict(s["source"][None], s["targets"][None], s["K"][None], precision="fp32")
                rows[-1]["flagged"] = not bool(out.translation_observable[0, 0])
    print(f"\n{args.record}: {len(rows)} scenes (preset {args.preset}, seed {args.seed}), medians\n")
    print("| translational parallax | scenes | translation deg | > 90 deg | rotation deg | rotation's flow error px "
          "| flow EPE px | true flow px |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for lo, hi in BINS:
        b = [r for r in rows if lo <= r["parallax"] < hi]
        if not b:
            continue

        def med(k: str) -> float:
            return statistics.median(r[k] for r in b)

        name = f"< {hi:g} px" if lo == 0 else (f"> {lo:g} px" if hi == math.inf else f"{lo:g}-{hi:g} px")
        flags = ""
        if model is not None:
            f_err = sorted(round(r["trans"]) for r in b if r["flagged"])
            kept = [r["trans"] for r in b if not r["flagged"]]
            flags = (f" {len(f_err)} flagged (translation errors {f_err}); the others' median "
                     f"{statistics.median(kept) if kept else float('nan'):.1f} |")
        print(f"| {name} | {len(b)} | {med('trans'):.1f} | {sum(r['trans'] > 90 for r in b)} | {med('rot'):.2f} | "
              f"{med('rot_px'):.2f} | {med('epe'):.2f} | {med('flow'):.1f} |{flags}")
    print("\n| scene kind | scenes | translation deg | rotation deg | flow EPE px | translational parallax px |")
    print("|---|---:|---:|---:|---:|---:|")
    for kind in sorted({r["kind"] for r in rows}):
        b = [r for r in rows if r["kind"] == kind]
        print(f"| {kind} | {len(b)} | {statistics.median(r['trans'] for r in b):.1f} | "
              f"{statistics.median(r['rot'] for r in b):.2f} | {statistics.median(r['epe'] for r in b):.2f} | "
              f"{statistics.median(r['parallax'] for r in b):.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
