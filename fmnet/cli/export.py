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
  fmd export --onnx fmd.onnx --size 320x256 --check-data ../shared/data/real/7scenes_redkitchen --check-format 7scenes \
      --check-option gap=2

The graph takes source (1,3,H,W), targets (1,N,3,H,W) float RGB in [0,1] and K (1,3,3) in pixels, in that
order, and returns depth (1,1,H,W), R (1,N,3,3), t (1,N,3), flows (1,N,2,H,W) and depth_network (1,1,H,W):
depth is FMD.predict's default (scaled by the triangulation of the flow), depth_network is
predict(depth_scale="network"). The input checks of predict are not in the graph: validate inputs before running
it (fmnet.export_onnx.check_export_inputs). --check runs onnxruntime and predict on inputs other than the ones the
graph was traced with (random images of another seed and, with the cli extra, a generated scene; --check-data adds
the first samples of a dataset) and compares depth (both scales, median |log ratio|), poses and flows; it exits
with 1 when a difference exceeds fmnet.export_onnx.CHECK_TOLERANCES.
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
                   help="run the exported file with onnxruntime and predict on inputs that are not the trace's "
                        "and compare depth, poses and flows")
    p.add_argument("--check-data", default=None, metavar="PATH",
                   help="also check on the first samples of this dataset (implies --check), e.g. 7-Scenes frames")
    p.add_argument("--check-format", default="7scenes", metavar="FORMAT",
                   help="loader of --check-data (any fmd eval --format; default 7scenes)")
    p.add_argument("--check-limit", type=int, default=2, metavar="K",
                   help="samples of --check-data to check (default 2)")
    p.add_argument("--check-option", action="append", default=[], metavar="KEY=VALUE",
                   help="make_dataset option of --check-data, TOML-typed (e.g. gap=2)")
    p.add_argument("--quiet", action="store_true", help="warnings only")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    import fmnet
    from fmnet.export_onnx import (CHECK_TOLERANCES, DEFAULT_OPSET, check_inputs_from_dataset,
                                   check_inputs_generated, check_onnx, export_onnx)

    if args.views < 1:
        raise ValueError(f"--views must be >= 1, got {args.views}")
    if args.check_limit < 1:
        raise ValueError(f"--check-limit must be >= 1, got {args.check_limit}")
    from fmnet.output_paths import check_output_file

    check_output_file(args.onnx, "--onnx")  # before the (slow) export
    W, H = args.size
    check_data = None
    if args.check_data is not None:  # checked before the (slow) export: a wrong path fails at once
        from fmnet.cli._evalcommon import check_dataset_options, parse_options

        if not Path(args.check_data).exists():
            raise FileNotFoundError(f"--check-data: {args.check_data} does not exist")
        check_options = parse_options(args.check_option)
        check_dataset_options(args.check_format, check_options, "--check-option")
        check_data = check_inputs_from_dataset(args.check_format, args.check_data, H, W, args.views,
                                               limit=args.check_limit, **check_options)
    model = fmnet.load(args.weights)
    path = export_onnx(model, args.onnx, width=W, height=H, views=args.views, opset=args.opset or DEFAULT_OPSET)
    print(f"wrote {path} ({W}x{H}, {args.views} target view{'s' if args.views > 1 else ''})")
    if not (args.check or check_data):
        return 0
    report = check_onnx(model, path, check_inputs_generated(H, W, args.views) + (check_data or []))
    print("onnxruntime vs predict: median |log depth ratio| (default depth / network scale), max |R diff|, "
          "max |flow diff|; predict's triangulation scale")
    for r in report:
        print(f"  {r['name']}: {r['depth_log_ratio_median']:.2e} / {r['depth_network_log_ratio_median']:.2e}, "
              f"{r['R_max_abs']:.2e}, {r['flow_max_abs']:.2e} px; scale {r['depth_scale']:.3g}"
              f"{'' if r['ok'] else '  DIFFERS'}")
    bad = [r["name"] for r in report if not r["ok"]]
    if bad:
        logger.error("onnxruntime differs from predict beyond %s on: %s", CHECK_TOLERANCES, ", ".join(bad))
        return 1
    return 0
