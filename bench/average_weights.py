"""Average the weights of several checkpoints of one network (``fmnet.train.average_weights``).

For the checkpoints a run keeps with ``log.keep_every`` (``OUT/checkpoints/step_NNNNNNN.pt``): the uniform
average of the last few, written as an ``FMD.save`` file (float16) with a ``.json`` record of its sources.

Usage::

    python bench/average_weights.py runs/run19/checkpoints/step_0001000.pt ... --to runs/run19_avg.pt
    python bench/average_weights.py --run runs/run19 --last 5 --to runs/run19_avg.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fmnet.train import average_weights


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("weights", nargs="*", help="weights files to average")
    p.add_argument("--run", type=Path, help="a run folder: average its kept step_*.pt checkpoints")
    p.add_argument("--last", type=int, default=0, help="with --run: only the last K kept checkpoints")
    p.add_argument("--to", required=True, type=Path)
    args = p.parse_args(argv)
    paths = [Path(w) for w in args.weights]
    if args.run is not None:
        kept = sorted((args.run / "checkpoints").glob("step_*.pt"))
        if not kept:
            p.error(f"{args.run}: no checkpoints/step_*.pt (train with log.keep_every > 0)")
        paths += kept[-args.last:] if args.last > 0 else kept
    if not paths:
        p.error("give weights files or --run")
    dest = average_weights(paths, args.to, command=" ".join(["python", "bench/average_weights.py", *sys.argv[1:]]))
    print(f"{dest}: the average of {len(paths)} checkpoints ({', '.join(x.name for x in paths)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
