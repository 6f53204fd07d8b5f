"""``fmd train``: run the staged training schedule of a TOML config, resume it, or export a run's weights."""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from pathlib import Path

__all__ = ["add_parser", "run"]

log = logging.getLogger("fmd.train")

EXAMPLES = """\
examples:
  fmd train --config cpu_small --out runs/small                             # a config installed with fmnet
  fmd train --config fmnet/configs/cpu_small.toml --out runs/small
  fmd train --config fmnet/configs/cpu_small.toml --out runs/small --resume
  fmd train --config fmnet/configs/default.toml --out runs/a --set optim.lr=1e-4 --set stages.flow.steps=500
  fmd train --config fmnet/configs/cpu_small.toml --out runs/x --check      # validate config and data only
  fmd train --export runs/small                                             # -> runs/small/export/fmd.pt
  fmd train --export runs/small --to fmnet/weights/fmd_default.pt           # ship a run's weights (explicitly)
  torchrun --nproc_per_node=2 -m fmnet train --config fmnet/configs/default.toml --out runs/ddp
"""


def add_parser(subparsers: argparse._SubParsersAction, name: str = "train", help: str = "") -> None:
    """Registers ``fmd train``."""
    p = subparsers.add_parser(name, help=help, description="Train the flow-motion, depth and fusion networks "
                              "stage by stage from a TOML config (see docs/training.md).",
                              epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="TOML config file, or the name of one installed with fmnet ("
                   "cpu_small, default, ...; default: all defaults)")
    p.add_argument("--out", type=Path, help="run folder: checkpoints, CSV/TensorBoard logs, PNG panels")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. optim.lr=1e-4, stages.flow.steps=200 (repeatable)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last.pt")
    p.add_argument("--overwrite", action="store_true", help="start a new run in OUT although it holds checkpoints "
                   "of an earlier one (last.pt, or only best.pt): they are replaced")
    p.add_argument("--budget-minutes", type=float, default=None, metavar="M",
                   help="stop after M CPU-minutes of the training process (validate, save; resumable with a "
                        "larger budget); same as --set budget_minutes=M")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:K (default: CUDA if available)")
    p.add_argument("--check", action="store_true", help="validate the config and the data, print the resolved "
                   "config and exit")
    p.add_argument("--export", type=Path, metavar="RUN", help="export RUN's final weights (fp16 .pt + .json "
                   "record + training-curve CSVs) instead of training")
    p.add_argument("--to", type=Path, default=None, help="destination of --export (default: RUN/export/fmd.pt; "
                   "the shipped weights are replaced only when named here)")
    p.add_argument("--export-checkpoint", choices=("best", "last"), default="best",
                   help="what --export writes: the best validation of the last stage (default) or the last weights")
    p.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs ``fmd train``; returns the exit code."""
    command = " ".join(["fmd", *(shlex.quote(a) for a in sys.argv[1:])])
    if args.export is not None:
        from fmnet.train.export import export_run

        dest = export_run(args.export, args.to or Path(args.export) / "export" / "fmd.pt", command=command,
                          checkpoint=args.export_checkpoint)
        record = json.loads(dest.with_suffix(".json").read_text())
        log.info("exported %s (%s, step %d of %d, sha256 %s)", dest, record["source_checkpoint"],
                 record["exported_step"], record["steps_total"], record["sha256"][:12])
        return 0
    from fmnet.train.config import config_to_dict, load_config

    overrides = list(args.overrides)
    if args.budget_minutes is not None:
        overrides.append(f"budget_minutes={args.budget_minutes}")
    cfg = load_config(args.config, overrides)
    if args.check:
        from fmnet.train.loop import check_data

        check_data(cfg)
        print(json.dumps(config_to_dict(cfg), indent=2))
        return 0
    if args.out is None:
        raise ValueError("--out: a run folder is needed (e.g. --out runs/small)")
    from fmnet.train.loop import train

    result = train(cfg, args.out, resume=args.resume, device=args.device, quiet=args.quiet, command=command,
                   overwrite=args.overwrite)
    log.info("done: %d steps in %s%s", result.step, result.out_dir,
             f"; exported {result.exported}" if result.exported else "")
    return 0
