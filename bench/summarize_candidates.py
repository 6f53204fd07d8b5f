"""One line per set and method of ``bench/eval_candidate.sh`` folders: median rotation / translation (deg) with the
translation's 95% interval, median L1-rel, samples.

Usage::

    python bench/summarize_candidates.py out/cand/shipped out/cand/run19
"""

from __future__ import annotations

import glob
import json
import os
import sys


def _f(x, d=3):
    return "-" if x is None else f"{x:.{d}f}"


def _ci(e):
    c = e.get("median_ci")
    return "" if not c or c[0] is None else f" [{_f(c[0], 1)}, {_f(c[1], 1)}]"


def main(argv=None) -> int:
    folders = sys.argv[1:] if argv is None else argv
    if not folders:
        print(__doc__)
        return 2
    for d in folders:
        for p in sorted(glob.glob(f"{d}/*.json")):
            for method, entry in json.load(open(p)).items():
                e = entry["2"]
                r, t = e["rot_deg"], e["trans_deg"]
                rt = "" if r["median"] is None else f"rot {_f(r['median'], 2)} trans {_f(t['median'], 1)}{_ci(t)}"
                print(f"{os.path.basename(d):14s} {os.path.basename(p)[:-5]:12s} {method:12s} {rt:40s} "
                      f"l1rel {_f(e['l1_rel']['median'])} n={e['samples']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
