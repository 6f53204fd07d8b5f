"""Benchmark: ``FMD.predict`` in one process, alternating between this tree's code and a commit's for named parts.

On a VM one process can run 20% slower or faster than another of the same code for its whole life, and the machine
itself drifts by as much within minutes (docs/performance.md), so a few-percent change of predict cannot be resolved
by comparing processes (``bench/predict_speed.py``). This bench swaps the changed parts in and out of the *same*
process instead: every round runs predict once with this tree's functions and once with the commit's (in turn
order), on the same inputs, and reports the median of each and of the per-round ratios.

``--swap MODULE[:ATTR,ATTR...]`` names the parts. Each MODULE's source at ``--commit`` (``git show``) is executed as a
shadow module, in the order given, with the shadows loaded before it standing in for their live modules while it
runs (so an old ``fmnet.model`` imports the old ``fmnet.photometric``); a module without ``:ATTR`` is only loaded
for that purpose. In the "commit" turns the ATTRs of the live modules are replaced by the shadow's; the rest of the
code is this tree's. The outputs of the two turns are compared like ``predict_speed.py``'s agreement columns.

Usage:
    python bench/predict_ab.py --commit efeada7 --threads 1 --rounds 30 \\
        --swap fmnet.photometric fmnet.model:_target_support fmgeo.cost_volume:_lattice
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _shadow(name: str, commit: str, stand_ins: dict[str, types.ModuleType]) -> types.ModuleType:
    """Module ``name`` as it was at ``commit``, its imports of ``stand_ins`` served by them."""
    live = importlib.import_module(name)
    path = Path(live.__file__).resolve().relative_to(ROOT)
    src = subprocess.run(["git", "show", f"{commit}:{path.as_posix()}"], cwd=ROOT, capture_output=True, text=True)
    if src.returncode:
        raise SystemExit(f"git show {commit}:{path}: {src.stderr.strip()}")
    mod = types.ModuleType(f"{name}@{commit}")
    mod.__file__ = str(ROOT / path)
    mod.__package__ = live.__package__
    sys.modules[mod.__name__] = mod  # (dataclasses look their module up there)
    saved = {k: sys.modules[k] for k in stand_ins}
    sys.modules.update(stand_ins)
    try:
        exec(compile(src.stdout, f"{commit}:{path}", "exec"), mod.__dict__)
    finally:
        sys.modules.update(saved)
    return mod


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--commit", required=True, help="the commit whose versions of the parts are timed")
    p.add_argument("--swap", nargs="+", required=True, help="MODULE[:ATTR,ATTR...] (see above)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--size", default="320x256", help="WxH (default 320x256)")
    args = p.parse_args(argv)
    if args.rounds < 1 or args.threads < 1:
        raise SystemExit("--rounds and --threads must be >= 1")

    import torch

    import fmgeo
    import fmnet
    from fmnet.data import make_dataset

    torch.set_num_threads(args.threads)
    shadows: dict[str, types.ModuleType] = {}
    patches = []  # (live module, attribute, new value, old value)
    for spec in args.swap:
        name, _, attrs = spec.partition(":")
        shadows[name] = _shadow(name, args.commit, dict(shadows))
        live = sys.modules[name]
        for a in filter(None, attrs.split(",")):
            if not hasattr(live, a) or not hasattr(shadows[name], a):
                raise SystemExit(f"{name}.{a}: not in both this tree and {args.commit}")
            patches.append((live, a, getattr(live, a), getattr(shadows[name], a)))
    if not patches:
        raise SystemExit("nothing to swap: give at least one MODULE:ATTR")

    def use(old: bool) -> None:
        for live, a, new_v, old_v in patches:
            setattr(live, a, old_v if old else new_v)

    w, h = (int(v) for v in args.size.lower().split("x"))
    s = make_dataset("synthetic", num_views=2, size=(w, h), preset="heldout", seed=2000)[0]
    model = fmnet.load()
    inputs = (s["source"][None], s["targets"][None], s["K"][None])
    times: dict[bool, list[float]] = {False: [], True: []}
    walls: dict[bool, list[float]] = {False: [], True: []}
    outs = {}
    with torch.no_grad():
        for old in (False, True):
            use(old)
            outs[old] = model.predict(*inputs)  # warm-up, and the outputs compared below
        for r in range(args.rounds):
            for old in ((False, True) if r % 2 == 0 else (True, False)):
                use(old)
                c0, w0 = time.process_time(), time.perf_counter()
                model.predict(*inputs)
                times[old].append(time.process_time() - c0)
                walls[old].append(time.perf_counter() - w0)
    use(False)
    new, old = times[False], times[True]
    ratios = [a / b for a, b in zip(new, old)]
    wratios = [a / b for a, b in zip(walls[False], walls[True])]
    a, b = outs[False], outs[True]
    dR = fmgeo.rotation_error_deg(a.R.flatten(0, 1).double(), b.R.flatten(0, 1).double()).max().item()
    dt = fmgeo.translation_error_deg(a.t.flatten(0, 1).double(), b.t.flatten(0, 1).double()).max().item()
    same = all(torch.equal(x, y) for x, y in ((a.depth, b.depth), (a.flows, b.flows), (a.valid, b.valid),
                                              (a.overlap, b.overlap), (a.rotation_ratio, b.rotation_ratio)))
    def quart(x: list[float]) -> str:
        q = statistics.quantiles(x, n=4) if len(x) > 1 else [x[0]] * 3
        return f"{q[1]:.3f} ({q[0]:.3f}-{q[2]:.3f})"

    print(f"predict {w}x{h}, {args.threads} thread(s), one process, {args.rounds} rounds (medians; ratios: median of "
          "the per-round ratios this tree / commit, quartiles)")
    print("| code | wall ms | wall ratio | CPU ms | CPU ratio |")
    print("|---|---:|---|---:|---|")
    print(f"| {args.commit}'s parts | {1e3 * statistics.median(walls[True]):.0f} | | "
          f"{1e3 * statistics.median(old):.0f} | |")
    print(f"| this tree | {1e3 * statistics.median(walls[False]):.0f} | {quart(wratios)} | "
          f"{1e3 * statistics.median(new):.0f} | {quart(ratios)} |")
    print(f"outputs: rotation / translation difference {dR:.2g} / {dt:.2g} deg; depth, flows, valid, overlap, "
          f"rotation_ratio {'identical' if same else 'DIFFER'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
