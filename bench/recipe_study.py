"""The budgeted recipe study of the generalisation work: arms at equal CPU time, scored on data training never sees.

Every arm warm-starts from the same weights (``--init``), trains ``--minutes`` CPU-minutes (``fmd train
--budget-minutes``; one thread, data generated in the training process so it is counted), a flow stage for about
60% of the budget and a depth stage for the rest, and is validated on the ``heldout`` generator configuration
(field scenes never trained on, the val half of the textures, fov 32-110 deg, depth/baseline 2.5-200) and on the
7-Scenes redkitchen subset (``--real``). The final validation rows of each arm and seed are printed as a markdown
table, with the mean over seeds.

Arms (each changes one thing against the one before it, then the paper's two ablations of the last):

- ``current``: the shipped recipe (default generator, regression pose heads, absolute log-depth);
- ``wide``: + the ``wide`` generator distribution;
- ``wide+essential``: + the essential-matrix pose solver;
- ``wide+essential+anchor``: + the triangulation-anchored depth (the recipe of the new shipped weights);
- ``...-nojoint`` (``joint = False``) and ``...-notri`` (``tri = False``): the paper's ablations of that recipe.

Usage (about ``arms x seeds x (minutes + 1)`` CPU-minutes; ``--jobs 2`` runs two arms at a time)::

    python bench/recipe_study.py --init runs/shipped_run3.pt --minutes 4 --seeds 0,1 --out runs/study
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

log = logging.getLogger("recipe_study")

ARMS = {
    "current": dict(preset="default", pose_solver="regression", depth_anchor="none"),
    "wide": dict(preset="wide", pose_solver="regression", depth_anchor="none"),
    "wide+essential": dict(preset="wide", pose_solver="essential", depth_anchor="none"),
    "wide+essential+anchor": dict(preset="wide", pose_solver="essential", depth_anchor="triangulation"),
    "wide+essential+anchor-nojoint": dict(preset="wide", pose_solver="essential",
                                               depth_anchor="triangulation", joint=False),
    "wide+essential+anchor-notri": dict(preset="wide", pose_solver="essential",
                                             depth_anchor="triangulation", tri=False),
}
METRICS = ("rot_deg", "trans_deg", "epe", "l1_rel")


def _toml(arm: dict, seed: int, init: str, minutes: float, real: str, size: str, val_samples: int) -> str:
    flow_steps = max(int(0.6 * minutes * 60 / 1.4), 1)  # about 1.4 CPU-s per flow step at 192x160, batch 4
    lines = [
        f"seed = {seed}", "threads = 1", f"budget_minutes = {minutes}",
        "[model]", 'preset = "small"', f'init = "{init}"', "init_partial = true",
        f'pose_solver = "{arm["pose_solver"]}"', f'depth_anchor = "{arm["depth_anchor"]}"',
        f'joint = {"true" if arm.get("joint", True) else "false"}',
        f'tri = {"true" if arm.get("tri", True) else "false"}',
        "[data]", 'format = "synthetic"', f'size = "{size}"', "num_workers = 0",
        f'options = {{ length = 1000000, seed = {100 + seed}, preset = "{arm["preset"]}" }}',
        "[val]", 'format = "synthetic"', f"samples = {val_samples}", "every = 0",
        f'options = {{ length = {val_samples}, seed = 2000, preset = "heldout" }}',
    ]
    if real:
        lines.append(f'extra = [{{ name = "7scenes", format = "7scenes", path = "{real}", samples = 8, '
                     'options = { gap = 2, stride = 10 } }]')
    lines += ["[optim]", "batch_size = 4", "lr = 3e-4", "grad_clip = 10.0", "motion_weight = 3.0",
              "[log]", "every = 10", "image_every = 0", "checkpoint_every = 50", "tensorboard = false",
              "[[stages]]", 'name = "flow"', f"steps = {flow_steps}", "lr = 3e-4", f"warmup = {min(10, flow_steps)}",
              "known_pose_prob = 0.3",
              "[[stages]]", 'name = "depth"', "steps = 100000", "lr = 3e-4", "warmup = 10",
              "known_pose_prob = 0.5"]
    return "\n".join(lines) + "\n"


def _last_row(path: Path) -> dict:
    if not path.is_file():
        return {}
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    return rows[-1] if rows else {}


def _run(name: str, arm: dict, seed: int, args: argparse.Namespace) -> dict:
    slug = name.replace("+", "_").replace(", ", "_").replace("=", "").lower()
    out = Path(args.out) / f"{slug}_s{seed}"
    cfg = Path(args.out) / f"{slug}_s{seed}.toml"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(_toml(arm, seed, args.init, args.minutes, args.real, args.size, args.val_samples))
    if not (out / "checkpoints" / "last.pt").is_file():
        cmd = [sys.executable, "-m", "fmnet", "train", "--config", str(cfg), "--out", str(out), "--quiet"]
        log.info("arm %s seed %d: %s", name, seed, " ".join(cmd))
        env = dict(os.environ, OMP_NUM_THREADS="1")
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if res.returncode != 0:
            log.error("arm %s seed %d failed:\n%s", name, seed, res.stderr[-2000:])
            return {"arm": name, "seed": seed, "error": res.stderr.strip().splitlines()[-1:]}
    train_rows = list(csv.DictReader(open(out / "train.csv")))
    row = {"arm": name, "seed": seed, "steps": int(train_rows[-1]["step"]) if train_rows else 0}
    for prefix, f in (("heldout", "val.csv"), ("7scenes", "val_7scenes.csv")):
        last = _last_row(out / f)
        for m in METRICS:
            v = last.get(m, "")
            row[f"{prefix}_{m}"] = float(v) if v not in ("", None) else None
    return row


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3g}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--init", required=True, help="weights every arm starts from")
    p.add_argument("--minutes", type=float, default=4.0, help="CPU-minutes per arm and seed")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--arms", default=",".join(ARMS), help="comma list of arm names (default all)")
    p.add_argument("--real", default="../shared/data/real/7scenes_redkitchen",
                   help="7-Scenes folder for the real validation ('' = none)")
    p.add_argument("--size", default="192x160")
    p.add_argument("--val-samples", type=int, default=16)
    p.add_argument("--jobs", type=int, default=1, help="arms run at the same time (one thread each)")
    p.add_argument("--out", default="runs/study")
    p.add_argument("--json", default=None, help="also write the rows as JSON here")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    names = [a.strip() for a in args.arms.split(",") if a.strip()]
    unknown = [a for a in names if a not in ARMS]
    if unknown:
        p.error(f"unknown arms {unknown}; known: {list(ARMS)}")
    if not Path(args.init).is_file():
        p.error(f"--init: no such file {args.init}")
    seeds = [int(s) for s in args.seeds.split(",")]
    jobs = [(n, ARMS[n], s) for n in names for s in seeds]
    with ThreadPoolExecutor(max_workers=max(args.jobs, 1)) as ex:
        rows = list(ex.map(lambda j: _run(*j, args), jobs))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    cols = [f"{p}_{m}" for p in ("heldout", "7scenes") for m in METRICS]
    head = ["arm", "seed", "steps"] + cols
    print(f"Recipe study: {args.minutes:g} CPU-minutes per arm, from {args.init}; validation: heldout generator "
          f"({args.val_samples} samples) and 7-Scenes (8 pairs) at {args.size}, own poses")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join([r["arm"], str(r["seed"]), str(r.get("steps", "-"))] +
                                [_fmt(r.get(c)) for c in cols]) + " |")
    for n in names:
        rs = [r for r in rows if r["arm"] == n and "error" not in r]
        means = []
        for c in cols:
            vals = [r[c] for r in rs if r.get(c) is not None]
            means.append(statistics.mean(vals) if vals else None)
        print("| " + " | ".join([f"**{n}** (mean)", ",".join(str(r["seed"]) for r in rs), "-"] +
                                [_fmt(v) for v in means]) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
