"""``fmd eval``: DeMoN-protocol evaluation of fmd / classic / COLMAP on any loader, per number of views."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from fmnet.cli._evalcommon import add_data_arguments, parse_methods, parse_views, run_evaluation, write_records

__all__ = ["add_parser", "run"]

log = logging.getLogger("fmd.eval")

EXAMPLES = """\
examples:
  fmd eval --format synthetic --option seed=1000 --views 2,4,6 --limit 50 --json out/eval.json
  fmd eval --format tum --data ../shared/data/real/tum_fr1_xyz_pairs --views 2 --method fmd,classic --md out/tum.md
  fmd eval --format gta --data /data/GTA-SfM/test --weights runs/small --views 2,3,4,5,6
"""


def add_parser(subparsers: argparse._SubParsersAction, name: str = "eval", help: str = "") -> None:
    """Registers ``fmd eval``."""
    p = subparsers.add_parser(name, help=help, description="Evaluate methods with the DeMoN protocol: rotation "
                              "and translation error (deg), L1-inv, sc-inv, L1-rel (optimal scale), flow EPE where "
                              "ground truth flow exists, and seconds per sample, per number of views.",
                              epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", default="fmd",
                   help="comma list of fmd, fmd-gtpose (the network given the ground-truth poses), fmd-classic "
                        "(given the classic pipeline's poses), classic, colmap, trivial (R = I, forward t, constant "
                        "depth), a name of the fmd.methods entry-point group, or module:callable (a method of your "
                        "own, docs/api.md) (default fmd)")
    p.add_argument("--views", default="2", help="comma list of numbers of views (source + targets), e.g. 2,4,6")
    add_data_arguments(p)
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    p.add_argument("--md", type=Path, default=None, help="write the markdown table")
    p.add_argument("--samples", type=Path, default=None, metavar="FILE",
                   help="write one JSON line per sample and method (its figures' values, failure, seconds): "
                        "fmnet.evaluate.results_from_records re-aggregates them")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs ``fmd eval``; prints the markdown table."""
    from fmnet.evaluate import results_markdown

    from fmnet.output_paths import check_output_file

    for option in ("json", "md", "samples"):  # before the evaluation: a path that cannot be written fails at once
        if getattr(args, option) is not None:
            check_output_file(getattr(args, option), f"--{option}")
    records: list[dict] = []
    results = run_evaluation(args, parse_methods(args.method), parse_views(args.views), records=records)
    table = results_markdown(results)
    print(table, end="")
    if args.md is not None:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(table)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    if args.samples is not None:
        write_records(args.samples, records)
    return 0
