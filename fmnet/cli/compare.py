"""``fmd compare``: fmd, the baselines and a user's own methods on the same samples, one side-by-side table."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from fmnet.cli._evalcommon import add_data_arguments, parse_methods, parse_views, run_evaluation, write_records

__all__ = ["add_parser", "run"]

log = logging.getLogger("fmd.compare")

EXAMPLES = """\
examples:
  fmd compare --format synthetic --option seed=1000 --methods fmd,classic --views 2 --limit 20 --out out/cmp
  fmd compare --format 7scenes --data ../shared/data/real/7scenes_redkitchen --methods fmd,classic,colmap --out out/7s
  PYTHONPATH=. fmd compare --format synthetic --methods my_methods:FarnebackTriangulation,fmd-gtpose,trivial --out out/m
"""


def add_parser(subparsers: argparse._SubParsersAction, name: str = "compare", help: str = "") -> None:
    """Registers ``fmd compare``."""
    p = subparsers.add_parser(name, help=help, description="Run several methods on the same samples and print "
                              "one side-by-side table (median [95% interval] / mean [95% interval] per figure, "
                              "failures, seconds per sample, which methods' intervals overlap); writes compare.md, "
                              "compare.csv, "
                              "compare.json (the `fmd eval --json` shape) and samples.jsonl (per sample and method) "
                              "to --out.", epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--methods", default="fmd,classic",
                   help="comma list of fmd, fmd-gtpose, fmd-classic, classic, colmap, trivial (R = I, forward t, "
                        "constant depth), a name of the fmd.methods entry-point group, or module:callable (a "
                        "method of your own, docs/api.md; the module importable, e.g. on PYTHONPATH) "
                        "(default fmd,classic)")
    p.add_argument("--views", default="2", help="comma list of numbers of views (default 2)")
    add_data_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="folder for compare.md / compare.csv / compare.json")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs ``fmd compare``; prints the side-by-side table."""
    from fmnet.evaluate import comparison_markdown, results_csv

    from fmnet.output_paths import check_output_dir, check_output_file

    check_output_dir(args.out, "--out")  # before the evaluation: a folder that cannot be written fails at once
    for name in ("compare.md", "compare.csv", "compare.json", "samples.jsonl"):
        check_output_file(args.out / name, "--out")
    records: list[dict] = []
    results = run_evaluation(args, parse_methods(args.methods), parse_views(args.views), records=records)
    table = comparison_markdown(results)
    print(table, end="")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "compare.md").write_text(table)
    (args.out / "compare.csv").write_text(results_csv(results))
    (args.out / "compare.json").write_text(json.dumps(results, indent=2) + "\n")
    write_records(args.out / "samples.jsonl", records)
    log.info("wrote %s/compare.{md,csv,json} and samples.jsonl", args.out)
    return 0
