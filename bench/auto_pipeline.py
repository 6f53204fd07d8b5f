"""The candidates of the default pipeline (``--poses auto``) side by side on one dataset, DeMoN's protocol.

Methods, all on the same samples: ``fmd`` (the network's own poses), ``fmd-auto`` (classic, else joint, else
network; network depth), ``auto-tri`` (the same poses, triangulated depth where the parallax allows),
``auto-nojoint`` (classic, else network), ``joint`` (the joint SIFT + flow solve first), ``classic`` (pose and plane
sweep). Prints the comparison table (95% intervals) and the pose sources used.

    python bench/auto_pipeline.py --format 7scenes --data ../shared/data/real/7scenes_redkitchen \\
        --option gap=2 --option stride=10 --limit 15
"""

from __future__ import annotations

import argparse
import collections
import json
import logging

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--format", required=True)
    p.add_argument("--data", default=None)
    p.add_argument("--size", default="320x256")
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--limit", type=int, default=15)
    p.add_argument("--option", action="append", default=[])
    p.add_argument("--methods", default="fmd,fmd-auto,auto-tri,auto-nojoint,joint,classic")
    p.add_argument("--weights", default=None)
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("baselines").setLevel(logging.ERROR)

    from baselines.classic import ClassicMethod
    from fmnet.cli._evalcommon import parse_options
    from fmnet.data import make_dataset
    from fmnet.evaluate import FMDMethod, comparison_markdown, evaluate
    from fmnet.io import parse_size
    from fmnet.model import load_any_model
    from fmnet.pipeline.auto import AutoConfig, AutoMethod

    model = load_any_model(args.weights)
    model.default_precision = "fp32"
    factories = {
        "fmd": lambda: FMDMethod(model),
        "fmd-auto": lambda: AutoMethod(model, precision="fp32"),
        "auto-tri": lambda: AutoMethod(model, AutoConfig(depth="triangulation"), precision="fp32"),
        "auto-sweep": lambda: AutoMethod(model, AutoConfig(depth="sweep"), precision="fp32"),
        "auto-netdepth": lambda: AutoMethod(model, AutoConfig(depth="network"), precision="fp32"),
        "auto-agree": lambda: AutoMethod(model, AutoConfig(sweep_agree=0.25), precision="fp32"),
        "auto-nojoint": lambda: AutoMethod(model, AutoConfig(sources=("classic", "network")), precision="fp32"),
        "joint": lambda: AutoMethod(model, AutoConfig(sources=("joint", "network")), precision="fp32"),
        "classic": lambda: ClassicMethod(),
    }
    sources: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)

    class Counted:
        """The method, counting the pose sources it reports."""

        def __init__(self, name, method):
            self.name, self.method = name, method

        def __call__(self, source, targets, K):
            out = self.method(source, targets, K)
            for s in (out.get("info") or {}).get("pose_sources", []):
                sources[self.name][s] += 1
            return out

    methods = {m: Counted(m, factories[m]()) for m in args.methods.split(",")}
    ds = make_dataset(args.format, args.data, num_views=args.views, size=parse_size(args.size),
                      **parse_options(args.option))
    records: list[dict] = []
    res = evaluate(methods, ds, limit=args.limit, progress=not args.quiet, records=records)
    print(comparison_markdown(res))
    for m, c in sources.items():
        print(f"{m}: pose sources {dict(c)}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"results": res, "sources": {m: dict(c) for m, c in sources.items()}}, fh, indent=1,
                      default=str)


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
