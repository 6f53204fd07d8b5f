"""``fmd export``: write the network as an ONNX graph for one image size and number of target views."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Optional

__all__ = ["add_parser", "run"]

logger = logging.getLogger("fmd.export")

EXAMPLES = """examples:
  fmd export --onnx fmd_320x256_2.onnx --size 320x256 --views 2
  fmd export --onnx fmd.onnx --size 640x480 --weights runs/x/checkpoints/best.pt --check

The graph takes source (1,3,H,W), targets (1,N,3,H,W) float RGB in [0,1] and K (1,3,3) in pixels, in that
order, and returns depth (1,1,H,W), R (1,N,3,3), t (1,N,3) and flows (1,N,2,H,W) as FMD.predict does. The
input checks of predict are not in the graph: validate inputs before running it
(fmnet.export_onnx.check_export_inputs). --check runs onnxruntime once on random images and compares its depth
with predict's (median |log ratio|).
"""


def add_parser(subparsers, name: str = "export", help: Optional[str] = None) -> argparse.ArgumentParser:
    from fmnet.cli.generate import parse_size

    p = subparsers.add_parser(name, help=help, description=help or __doc__, epilog=EXAMPLES,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--onnx", required=True, type=Path, metavar="PATH", help="output .onnx file")
    p.add_argument("--size", required=True, type=parse_size, metavar="WxH", help="image size, e.g. 320x256")
    p.add_argument("--views", type=int, default=1, metavar="N", help="number of target views (default 1)")
    p.add_argument("--weights", type=Path, default=None, metavar="PATH",
                   help="an FMD.save file or training checkpoint (default: the shipped weights)")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default 17)")
    p.add_argument("--check", action="store_true",
                   help="run the exported file with onnxruntime and compare its depth with predict's")
    p.add_argument("--quiet", action="store_true", help="warnings only")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    import fmnet
    from fmnet.export_onnx import DEFAULT_OPSET, compare_with_predict, export_onnx

    if args.views < 1:
        raise ValueError(f"--views must be >= 1, got {args.views}")
    W, H = args.size
    model = fmnet.load(args.weights)
    path = export_onnx(model, args.onnx, width=W, height=H, views=args.views, opset=args.opset or DEFAULT_OPSET)
    print(f"wrote {path} ({W}x{H}, {args.views} target view{'s' if args.views > 1 else ''})")
    if args.check:
        err = compare_with_predict(model, path)
        print(f"onnxruntime vs predict: median |log depth ratio| {err['depth_log_ratio_median']:.2e}, "
              f"max |R diff| {err['R_max_abs']:.2e}, max |flow diff| {err['flow_max_abs']:.2e} px")
    return 0
