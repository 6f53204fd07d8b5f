"""Benchmark: passes over the epipolar levels (``FlowMotionConfig.pose_passes``, issue 21 item 2), side by side.

Each pass after the first re-runs levels 2-1 from the same level-3 flow, sampling their cost volumes along the
epipolar lines of the previous pass's level-1 pose instead of the level-3 pose. Parameter-free, so the shipped (or
any) weights are scored with 1, 2, 3 passes on the same samples: the held-out frame ranges of the shared real
sequences (``teacher`` format, ground truth; KITTI at the driving aspect 320x96, the size ``FMD.predict`` gives its
1242x375 frames) and held-out generated scenes. Median pose errors with 95 % bootstrap intervals, the mean depth
L1-rel with the network's own pose, the flow EPE, and seconds per sample.

Command (one thread)::

    python bench/pose_passes.py --weights fmnet/weights/fmd_default.pt --passes 1,2,3
    python bench/pose_passes.py --passes 1,2,3 --size own --sets 7scenes,hololens,kitti,tum_xyz,heldout
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import torch

from fmnet.data import make_dataset
from fmnet.evaluate import FMDMethod, evaluate
from fmnet.model import FMD, load_any_model

SETS = {
    "7scenes": ("7scenes", "7scenes_redkitchen", {"gap": 2}, {"gap": 2, "stride": 2}, None),
    "hololens": ("folder", "hololens_dvmvs", {"gap": 2}, {"gap": 2, "stride": 2}, None),
    "kitti320": ("kitti", "kitti_odometry_stretch", {"gap": 1, "camera": 0}, {"gap": 2, "camera": 0}, "320x96"),
    "kitti": ("kitti", "kitti_odometry_stretch", {"gap": 1, "camera": 0}, {"gap": 2, "camera": 0}, None),
    "tum_xyz": ("tum", "tum_fr1_xyz_pairs", None, None, None),
}


def _dataset(name: str, data: Path, cache: Path, size: tuple[int, int]):
    if name == "heldout":
        return make_dataset("synthetic", None, num_views=2, size=size, length=16, seed=2000, preset="heldout")
    fmt, path, opts, val_opts, src_size = SETS[name]
    src: dict = {"name": name, "format": fmt, "path": path}
    if opts is None:
        src["split"] = "val"
    else:
        src.update(options=opts, val_options=val_opts)
    if src_size:
        src["size"] = src_size
    return make_dataset("teacher", data, num_views=2, size=size, sources=[src], split="val", cache_dir=cache,
                        progress=False)


OWN_SIZES = {"7scenes": (640, 480), "hololens": (540, 360), "kitti": (1241, 376), "tum_xyz": (640, 480),
             "heldout": (320, 256)}


def _size(spec: str, name: str) -> tuple[int, int]:
    if spec == "own":
        return OWN_SIZES[name]
    w, h = (int(v) for v in spec.lower().split("x"))
    return w, h


def _fmt(fig: dict | None) -> str:
    if not fig or fig.get("median") is None:
        return "-"
    ci = fig.get("median_ci")
    return f"{fig['median']:.3g} [{ci[0]:.3g}, {ci[1]:.3g}]" if ci else f"{fig['median']:.3g}"


def _mean(fig: dict | None) -> str:
    return "-" if not fig or fig.get("mean") is None else f"{fig['mean']:.3g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped weights)")
    ap.add_argument("--passes", default="1,2,3", help="comma list of pose_passes values")
    ap.add_argument("--sets", default="7scenes,hololens,kitti320,tum_xyz,heldout")
    ap.add_argument("--data", type=Path, default=Path("../shared/data/real"))
    ap.add_argument("--cache", type=Path, default=Path("runs/teacher_cache"), help="teacher cache (split records)")
    ap.add_argument("--size", default="192x160",
                    help="WxH of every set, or 'own': each set at its frames' own size (7-Scenes, TUM 640x480, "
                         "HoloLens 540x360, KITTI 1241x376, generated 320x256), which predict shrinks to its working "
                         "size")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    base = load_any_model(args.weights)
    methods = {}
    for k in (int(v) for v in args.passes.split(",")):
        cfg = base.config.replace(flow=dataclasses.replace(base.config.flow, pose_passes=k))
        m = FMD(cfg)
        m.load_state_dict(base.state_dict(), strict=True)
        methods[f"passes={k}"] = FMDMethod(m.eval())
    paired: dict = {}
    print("| set | passes | rot (deg) | trans (deg) | L1-rel own pose | EPE (px) | s/sample | samples |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.sets.split(","):
        ds = _dataset(name, args.data, args.cache, _size(args.size, name))
        recs: list[dict] = []
        res = evaluate(methods, ds, progress=not args.quiet, desc=name, records=recs)
        for r in recs:
            paired.setdefault((r["method"], name, r["index"]), r)
        for meth, by_views in res.items():
            e = by_views["2"]
            print(f"| {name} | {meth.split('=')[1]} | {_fmt(e.get('rot_deg'))} | {_fmt(e.get('trans_deg'))} | "
                  f"{_mean(e.get('l1_rel'))} | {_mean(e.get('epe'))} | {e.get('seconds_per_sample') or 0:.2f} | "
                  f"{e['samples']} |", flush=True)
    _paired_table(paired, list(methods), args.sets.split(","))
    return 0


def _first(record: dict, key: str) -> float | None:
    v = None if record.get("failed") else record.get("values", {}).get(key)
    return float(v[0]) if v else None


def _paired_table(paired: dict, methods: list[str], sets: list[str]) -> None:
    """Per pair against the first method: on how many pairs each other method's error is lower (sign test)."""
    from fmnet.stats import sign_test_p

    print("\n| against " + methods[0] + " | set(s) | rot lower | trans lower |")
    print("|---|---|---|---|")
    for m in methods[1:]:
        for group in [[s] for s in sets] + [[s for s in sets if s != "heldout"]]:
            counts = {}
            for key in ("rot_deg", "trans_deg"):
                pairs = [(_first(paired[(methods[0], s, i)], key), _first(r, key)) for (mm, s, i), r in paired.items()
                         if mm == m and s in group and (methods[0], s, i) in paired]
                pairs = [(a, b) for a, b in pairs if a is not None and b is not None and a != b]
                lower = sum(b < a for a, b in pairs)
                counts[key] = f"{lower}/{len(pairs)} (p = {sign_test_p(lower, len(pairs)):.2g})"
            label = group[0] if len(group) == 1 else "real (" + ", ".join(group) + ")"
            print(f"| {m} | {label} | {counts['rot_deg']} | {counts['trans_deg']} |", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
