"""``fmd demo``: a synthetic scene, the shipped weights on 2 and 4 views, the classic baseline beside them.

A thin wrapper of :func:`fmnet.pipeline.run_demo` (which renders the scene with ground truth, runs the model on its
source with 1 target and with 3 targets, writes everything ``fmd infer`` writes to ``OUT/views2`` and ``OUT/views4``
and scores the classic SIFT + 8-point + plane-sweep baseline beside it): this module parses the arguments, loads the
model and prints the table (DeMoN's protocol: rotation and translation-direction angles in degrees; depth after
least-squares scaling).
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path

from fmnet.io import parse_size
from fmnet.model import DEFAULT_WEIGHTS
from fmnet.pipeline import load_model, resolve_device
from fmnet.pipeline.demo import DEFAULT_SIZE, errors_against_truth, run_demo

__all__ = ["add_parser", "run", "errors_against_truth"]

log = logging.getLogger("fmd.demo")

DESCRIPTION = ("Render a synthetic scene with ground truth, run the network on 2 and on 4 of its views, write the "
               "outputs of 'fmd infer', and print pose and depth errors beside the classic baseline's. Needs no data.")

EPILOG = """\
examples:
  fmd demo                            # shipped weights, scene seed 2000, outputs in demo_out/
  fmd demo --seed 2003 --out /tmp/d   # another scene
  fmd demo --weights runs/x/best.pt --size 256x192
  fmd demo --no-classic               # only the network (the classic baseline takes most of the time)

output: OUT/views2/ and OUT/views4/ hold the files of 'fmd infer' (depth, flow, poses, point cloud, summary.png
with the ground truth beside the prediction), gt_depth.npy and classic_depth_color.png.
"""


def add_parser(subparsers, name: str = "demo", help: str | None = None) -> argparse.ArgumentParser:
    """Register ``fmd demo`` on an argparse subparsers object and set ``func``."""
    p = subparsers.add_parser(name, help=help, description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="demo_out", metavar="DIR", help="output folder (default: demo_out)")
    p.add_argument("--weights", metavar="PATH", help="an FMD.save file, a training checkpoint or a run folder "
                   "(default: the shipped fmnet/weights/fmd_default.pt)")
    p.add_argument("--seed", type=int, default=2000,
                   help="base seed of the generated scene (default: 2000, the held-out test split of docs/results.md; "
                        "the shipped weights were trained on seeds 0-2 and validated on 1000)")
    p.add_argument("--size", type=parse_size, metavar="WxH",
                   help="image size (default: 320x256, the evaluation size of docs/results.md)")
    p.add_argument("--device", default=None, metavar="cpu|cuda", help="default: cuda when available, else cpu")
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="auto",
                   help="network precision: auto (default: bf16 where the CPU has AMX or AVX-512 bf16 or the GPU "
                        "has bf16, "
                        "else fp32, logged), fp32, or bf16 (autocast; the geometry stays float32)")
    p.add_argument("--no-classic", action="store_true", help="skip the classic baseline")
    p.add_argument("--quiet", action="store_true", help="no progress bar; the table is still printed")
    p.set_defaults(func=run)
    return p


def _fmt(x: float, spec: str) -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def _print_table(rows: list[dict], header_line: str) -> None:
    print(header_line)
    cols = ("views", "method", "rot err (deg)", "trans err (deg)", "L1-inv", "sc-inv", "L1-rel", "flow EPE (px)",
            "time (s)")
    specs = (None, None, ".2f", ".2f", ".4f", ".3f", ".3f", ".2f", ".1f")
    keys = ("views", "method", "rot_deg", "trans_deg", "l1_inv", "sc_inv", "l1_rel", "epe", "time")
    widths = [max([len(c)] + [len(str(r[k])) for r in rows]) if i < 2 else len(c)
              for i, (c, k) in enumerate(zip(cols, keys))]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)))
    for r in rows:
        cells = [str(r[k]) if spec is None else _fmt(r.get(k), spec) for k, spec in zip(keys, specs)]
        line = "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
        print(line + (f"  ({r['note']})" if r.get("note") else ""))
    print("fmd: the network (fmd infer --poses network: FMD.predict, its pose from corner tracks on its flow); "
          "fmd-auto: the default pipeline (fmd infer: per target the best pose source, named in the note);")
    print("fmd+classic-pose: the network given the classic pipeline's poses (fmd infer --poses classic).")
    print("rot / trans err: angle to the ground-truth rotation / translation direction; flow EPE: end-point error;")
    print("all means over the targets. Depth: DeMoN's metrics after least-squares scaling. Lower is better; "
          "- = no estimate.")


def run(args: argparse.Namespace) -> int:
    """Run ``fmd demo`` with parsed arguments; returns the exit code."""
    start = time.perf_counter()
    device = resolve_device(args.device)
    try:
        model, _ = load_model(args.weights, device)
        model.default_precision = args.precision  # FMD.predict's precision (fmnet/precision.py)
    except FileNotFoundError:
        if args.weights is not None:
            raise
        raise FileNotFoundError(
            f"the demo needs the shipped weights {DEFAULT_WEIGHTS}, which are missing. Train and export them with "
            "`fmd train --config fmnet/configs/cpu_small.toml --out runs/small` then "
            "`fmd train --export runs/small` (see docs/training.md), or pass --weights PATH") from None
    if not args.no_classic:
        logging.getLogger("baselines").setLevel(logging.WARNING)  # its per-target INFO lines would break the bar
    size = args.size or DEFAULT_SIZE
    result = run_demo(model, out=args.out, seed=args.seed, size=size, classic=not args.no_classic,
                      progress=not args.quiet)
    weights = args.weights or "the shipped weights (fmnet/weights/fmd_default.pt)"
    _print_table(result.rows, f"fmd demo: synthetic scene seed {args.seed}, {size[0]}x{size[1]}, {weights}, "
                              f"on {device.type}")
    out_root = Path(args.out)
    print(f"outputs: {out_root / 'views2'}/ and {out_root / 'views4'}/ (open summary.png); total "
          f"{time.perf_counter() - start:.0f} s")
    return 0
