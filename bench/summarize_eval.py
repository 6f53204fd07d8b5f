"""A compact table from ``fmd eval --json`` files: one row per weights file, set and view count.

Columns: own-pose rotation and translation error (median deg), depth L1-rel with the network's own poses and
with the true poses (``fmd-gtpose``; mean over samples, as DeMoN's protocol averages), flow EPE with the true
poses (mean px), each with its bootstrap 95% interval.

Usage::

    python bench/summarize_eval.py run3=out/gen/run3 run4=out/gen/run4 --sets heldout,7scenes
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _cell(fig: dict | None, key: str = "median") -> str:
    if not fig or fig.get(key) is None:
        return "-"
    ci = fig.get(f"{key}_ci")
    return f"{fig[key]:.3g} [{ci[0]:.3g}, {ci[1]:.3g}]" if ci else f"{fig[key]:.3g}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="NAME=FOLDER with SET.json files from fmd eval --json")
    p.add_argument("--sets", default="heldout,7scenes")
    args = p.parse_args(argv)
    print("| weights | set | views | rot (deg, median) | trans (deg, median) | L1-rel own pose (mean) | "
          "L1-rel true pose (mean) | EPE true pose (px, mean) | samples |")
    print("|---|---|---|---|---|---|---|---|---|")
    for spec in args.runs:
        name, folder = spec.split("=", 1)
        for s in args.sets.split(","):
            f = Path(folder) / f"{s}.json"
            if not f.is_file():
                continue
            d = json.loads(f.read_text())
            own, gt = d.get("fmd", {}), d.get("fmd-gtpose", {})
            for v in sorted(own, key=int):
                e, g = own[v], gt.get(v, {})
                print(f"| {name} | {s} | {v} | {_cell(e.get('rot_deg'))} | {_cell(e.get('trans_deg'))} | "
                      f"{_cell(e.get('l1_rel'), 'mean')} | {_cell(g.get('l1_rel'), 'mean')} | "
                      f"{_cell(g.get('epe'), 'mean')} | {e.get('samples', '-')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
