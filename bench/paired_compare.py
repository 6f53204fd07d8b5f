"""Paired comparison of two weights files over the same held-out pairs (``bench/eval_paired.sh`` records).

Per set and over all real pairs: on how many pairs B's error is lower than A's (rotation, translation, own-pose
L1-rel), the two-sided sign test over the pairs where they differ, and the medians; the generated held-out
configuration on a line of its own (not in the "all" lines); the fresh real sets (``FRESH``) also pooled on
"fresh" lines. Over all real pairs and on the generated lines also
the geometric mean of B's error over A's, pair by pair, with its bootstrap 95% interval, and the Wilcoxon
signed-rank p of the log ratios (``fmnet.stats.paired_log_ratio``: it weighs how much lower, not only which way).

Usage::

    python bench/paired_compare.py TAG_A TAG_B        # out/paired/TAG_A and out/paired/TAG_B
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

from fmnet.stats import paired_log_ratio, sign_test_p

SETS = ("7scenes", "hololens", "kitti", "tum_xyz")  # the real held-out pairs, summed in the "all" lines
# reported apart, where both folders have them: the fresh real sets (held-out pairs no weights file was chosen on,
# bench/eval_paired.sh; fox: the NeRF fox capture) and the generated held-out configuration (heldout64: 64 scenes; heldout64b: 64 of seed 3000; heldout64c: 64 of seed 4000)
EXTRA = ("tum_rpy", "kitti_right", "fox", "heldout", "heldout64", "heldout64b", "heldout64c")
FRESH = ("tum_rpy", "kitti_right", "fox")  # real pairs no shipped file was chosen on, also pooled on "fresh" lines
KEYS = ("rot_deg", "trans_deg", "l1_rel")


def _load(tag: str, name: str) -> dict:
    """The per-pair values of one set of a tag (one method's records: bench/eval_paired.sh writes one per file)."""
    out, methods = {}, set()
    with open(f"out/paired/{tag}/{name}.jsonl") as fh:
        for line in fh:
            r = json.loads(line)
            methods.add(r["method"])
            if not r["failed"]:
                out[r["sample"]] = r["values"]
    if len(methods) > 1:
        raise SystemExit(f"out/paired/{tag}/{name}.jsonl holds records of several methods ({sorted(methods)}): "
                         "one method per file")
    return out


def _ratio(xs, ys) -> str:
    r = paired_log_ratio(xs, ys)
    if r["ratio"] is None:
        return ""
    iv = "" if r["interval"] is None else f" [{r['interval'][0]:.2f}, {r['interval'][1]:.2f}]"
    p = "" if r["wilcoxon_p"] is None else f", Wilcoxon p = {r['wilcoxon_p']:.2g}"
    return f", B/A {r['ratio']:.2f}{iv}{p}"


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print(__doc__)
        return 2
    a_tag, b_tag = args
    tot = {k: [0, 0] for k in KEYS}
    every = {k: ([], []) for k in KEYS}
    fresh = {k: ([], []) for k in KEYS}  # the fresh real sets pooled (FRESH)
    for name in SETS + EXTRA:
        if name in EXTRA and not all(Path(f"out/paired/{t}/{name}.jsonl").is_file() for t in (a_tag, b_tag)):
            continue
        a, b = _load(a_tag, name), _load(b_tag, name)
        common = sorted(set(a) & set(b))
        line = f"{name:9s} n={len(common):2d}"
        for k in KEYS:
            pairs = [(a[c][k][0], b[c][k][0]) for c in common if a[c].get(k) and b[c].get(k)]
            if not pairs:
                continue
            lower = sum(y < x for x, y in pairs)
            n = sum(y != x for x, y in pairs)
            if name in FRESH:
                fresh[k][0].extend(x for x, _ in pairs)
                fresh[k][1].extend(y for _, y in pairs)
            if name in EXTRA:
                line += (f" | {k} {b_tag} lower {lower}/{n} (p = {sign_test_p(lower, n):.2g}) median "
                         f"{statistics.median(x for x, _ in pairs):.3g} -> {statistics.median(y for _, y in pairs):.3g}"
                         + _ratio([x for x, _ in pairs], [y for _, y in pairs]))
                continue
            tot[k][0] += lower
            tot[k][1] += n
            every[k][0].extend(x for x, _ in pairs)
            every[k][1].extend(y for _, y in pairs)
            line += (f" | {k} {b_tag} lower {lower}/{n} median {statistics.median(x for x, _ in pairs):.3g} -> "
                     f"{statistics.median(y for _, y in pairs):.3g}")
        print(line)
    for k, (lower, n) in tot.items():
        if n:
            print(f"all {k}: {b_tag} lower on {lower}/{n}, sign test p = {sign_test_p(lower, n):.3g}, median "
                  f"{statistics.median(every[k][0]):.3g} -> {statistics.median(every[k][1]):.3g}"
                  + _ratio(every[k][0], every[k][1]))
    for k, (xs, ys) in fresh.items():
        if xs:
            lower = sum(y < x for x, y in zip(xs, ys))
            n = sum(y != x for x, y in zip(xs, ys))
            print(f"fresh {k} ({', '.join(FRESH)} pooled, where present): {b_tag} lower on {lower}/{n}, sign test "
                  f"p = {sign_test_p(lower, n):.3g}, median {statistics.median(xs):.3g} -> {statistics.median(ys):.3g}"
                  + _ratio(xs, ys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
