"""``fmd demo``: a synthetic scene, the shipped weights on 2 and 4 views, the classic baseline beside them.

Needs no data: the project's scene generator renders one scene with ground truth (``--seed``), the model runs on
its source with 1 target and with 3 targets, everything ``fmd infer`` writes goes to ``OUT/views2`` and
``OUT/views4``, and a table compares the pose and depth errors with those of the classic SIFT + 8-point + plane-sweep
baseline (DeMoN's protocol: rotation and translation-direction angles in degrees; depth after least-squares scaling).
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path

import torch

from fmnet.cli.infer import _check_out, _validity, load_model, predict_views, resolve_device
from fmnet.io import parse_size, write_depth_npy, write_image, write_prediction
from fmnet.io.visualize import color_from_inverse_depth, inverse_depth_range
from fmnet.model import DEFAULT_WEIGHTS

__all__ = ["add_parser", "run", "errors_against_truth"]

log = logging.getLogger("fmd.demo")

DEFAULT_SIZE = (320, 256)
DESCRIPTION = ("Render a synthetic scene with ground truth, run the network on 2 and on 4 of its views, write the "
               "outputs of 'fmd infer', and print pose and depth errors beside the classic baseline's. Needs no data.")
VIEWS = (2, 4)

EPILOG = """\
examples:
  fmd demo                            # shipped weights, scene seed 2000, outputs in demo_out/
  fmd demo --seed 2003 --out /tmp/d   # another scene
  fmd demo --weights runs/x/best.pt --size 256x192
  fmd demo --no-classic               # only the network (the classic baseline takes most of the time)

output: OUT/views2/ and OUT/views4/ hold the files of 'fmd infer' (depth, flow, poses, point cloud, summary.png
with the ground truth beside the prediction), gt_depth.npy and classic_depth_color.png.
"""


def add_parser(subparsers, name: str = "demo", help: str | None = None) -> argparse.ArgumentParser:
    """Register ``fmd demo`` on an argparse subparsers object and set ``func``."""
    p = subparsers.add_parser(name, help=help, description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="demo_out", metavar="DIR", help="output folder (default: demo_out)")
    p.add_argument("--weights", metavar="PATH", help="an FMD.save file, a training checkpoint or a run folder "
                   "(default: the shipped fmnet/weights/fmd_default.pt)")
    p.add_argument("--seed", type=int, default=2000,
                   help="base seed of the generated scene (default: 2000, the held-out test split of docs/results.md; "
                        "the shipped weights were trained on seeds 0-2 and validated on 1000)")
    p.add_argument("--size", type=parse_size, metavar="WxH",
                   help="image size (default: 320x256, the evaluation size of docs/results.md)")
    p.add_argument("--device", default=None, metavar="cpu|cuda", help="default: cuda when available, else cpu")
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="auto",
                   help="network precision: auto (default: bf16 where the CPU has AMX bf16 or the GPU has bf16, "
                        "else fp32, logged), fp32, or bf16 (autocast; the geometry stays float32)")
    p.add_argument("--no-classic", action="store_true", help="skip the classic baseline")
    p.add_argument("--quiet", action="store_true", help="no progress bar; the table is still printed")
    p.set_defaults(func=run)
    return p


def errors_against_truth(R: torch.Tensor, t: torch.Tensor, depth: torch.Tensor, R_gt: torch.Tensor,
                         t_gt: torch.Tensor, depth_gt: torch.Tensor, valid: torch.Tensor | None = None,
                         flows: torch.Tensor | None = None, flows_gt: torch.Tensor | None = None,
                         flows_valid: torch.Tensor | None = None) -> dict[str, float]:
    """Mean rotation / translation-direction errors and flow EPE over targets, DeMoN depth metrics, of one sample.

    The same metrics as ``fmd eval`` (``fmnet.evaluate.sample_metrics``), averaged over the targets.

    Args:
        R: ``(N, 3, 3)``, ``t``: ``(N, 3)`` predicted ``T_tgt_src``; ``depth``: ``(H, W)`` or ``(1, H, W)``.
        R_gt, t_gt, depth_gt: the ground truth, same shapes.
        valid: optional ``(N,)`` bool, the targets whose pose exists (a method's failed targets are left out).
        flows, flows_gt: optional ``(N, 2, H, W)`` predicted and true flow; ``flows_valid``: ``(N, 1, H, W)``.

    Returns:
        ``rot_deg``, ``trans_deg``, ``l1_inv``, ``sc_inv``, ``l1_rel``, ``epe``; NaN where nothing is valid (no
        pose, no pixel with depth > 0, no flow).
    """
    from fmgeo import depth_metrics, flow_epe, rotation_error_deg, translation_error_deg

    keep = torch.ones(R.shape[0], dtype=torch.bool) if valid is None else valid.bool()
    nan = float("nan")
    rot = trans = nan
    if keep.any():
        rot = float(rotation_error_deg(R[keep].double(), R_gt[keep].double()).mean())
        trans = float(translation_error_deg(t[keep].double(), t_gt[keep].double()).mean())
    H, W = depth_gt.shape[-2:]
    d = depth.double().reshape(1, 1, H, W)
    out = {"rot_deg": rot, "trans_deg": trans, "l1_inv": nan, "sc_inv": nan, "l1_rel": nan, "epe": nan}
    if flows is not None and flows_gt is not None:
        epe = flow_epe(flows.double(), flows_gt.double(), flows_valid)
        epe = epe[torch.isfinite(epe)]
        out["epe"] = float(epe.mean()) if epe.numel() else nan
    if (d > 0).any():
        m = depth_metrics(d, depth_gt.double().reshape(1, 1, H, W))
        out.update(l1_inv=float(m["l1_inv"][0]), sc_inv=float(m["sc_inv"][0]), l1_rel=float(m["l1_rel"][0]))
    return out


def _fmt(x: float, spec: str) -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def _print_table(rows: list[dict], header_line: str) -> None:
    print(header_line)
    cols = ("views", "method", "rot err (deg)", "trans err (deg)", "L1-inv", "sc-inv", "L1-rel", "flow EPE (px)",
            "time (s)")
    specs = (None, None, ".2f", ".2f", ".4f", ".3f", ".3f", ".2f", ".1f")
    keys = ("views", "method", "rot_deg", "trans_deg", "l1_inv", "sc_inv", "l1_rel", "epe", "time")
    widths = [max([len(c)] + [len(str(r[k])) for r in rows]) if i < 2 else len(c)
              for i, (c, k) in enumerate(zip(cols, keys))]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)))
    for r in rows:
        cells = [str(r[k]) if spec is None else _fmt(r.get(k), spec) for k, spec in zip(keys, specs)]
        line = "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
        print(line + (f"  ({r['note']})" if r.get("note") else ""))
    print("fmd+classic-pose: the network given the classic pipeline's poses (fmd infer --poses classic).")
    print("rot / trans err: angle to the ground-truth rotation / translation direction; flow EPE: end-point error;")
    print("all means over the targets. Depth: DeMoN's metrics after least-squares scaling. Lower is better; "
          "- = no estimate.")


def run(args: argparse.Namespace) -> int:
    """Run ``fmd demo`` with parsed arguments; returns the exit code."""
    from tqdm import tqdm

    from fmnet.data import make_dataset

    start = time.perf_counter()
    device = resolve_device(args.device)
    try:
        model, _ = load_model(args.weights, device)
        model.default_precision = args.precision  # FMD.predict's precision (fmnet/precision.py)
    except FileNotFoundError as exc:
        if args.weights is not None:
            raise
        raise FileNotFoundError(
            f"the demo needs the shipped weights {DEFAULT_WEIGHTS}, which are missing. Train and export them with "
            "`fmd train --config fmnet/configs/cpu_small.toml --out runs/small` then "
            "`fmd train --export runs/small` (see docs/training.md), or pass --weights PATH") from None
    size = args.size or DEFAULT_SIZE
    steps = ["scene"] + [f"{who} {v} views" for v in VIEWS for who in ("fmd",) + (() if args.no_classic else
                                                                               ("classic",))]
    bar = tqdm(total=len(steps), desc="fmd demo", unit="step", disable=args.quiet)

    bar.set_postfix_str("rendering the scene")
    dataset = make_dataset("synthetic", num_views=max(VIEWS), size=size, seed=args.seed, length=1)
    sample = dataset[0]
    bar.update()
    source, K = sample["source"], sample["K"].double()
    R_gt_all, t_gt_all = sample["T_tgt_src"][:, :3, :3], sample["T_tgt_src"][:, :3, 3]
    depth_gt = sample["depth"][0]
    classic = None
    if not args.no_classic:
        from baselines.classic import ClassicMethod

        classic = ClassicMethod()
        logging.getLogger("baselines").setLevel(logging.WARNING)  # its per-target INFO lines would break the bar
    out_root = Path(args.out)
    _check_out(out_root)
    rows = []
    for views in VIEWS:
        n = views - 1
        targets, R_gt, t_gt = sample["targets"][:n], R_gt_all[:n], t_gt_all[:n]
        folder = out_root / f"views{views}"
        bar.set_postfix_str(f"fmd, {views} views")
        t0 = time.perf_counter()
        depth, flows, T = predict_views(model, source, targets, K)
        elapsed = time.perf_counter() - t0
        err = errors_against_truth(T[:, :3, :3], T[:, :3, 3], depth, R_gt, t_gt, depth_gt, flows=flows,
                                   flows_gt=sample["flow"][:n], flows_valid=sample["flow_valid"][:n])
        rows.append(dict(views=views, method="fmd", time=elapsed, **err))
        names = [f"target{i + 1}.png" for i in range(n)]
        valid, info, warnings = _validity(flows, K, T, names, "source.png", source, targets)
        extras = {"gt_depth.npy": lambda path: write_depth_npy(path, depth_gt)}
        bar.update()
        if classic is not None:
            bar.set_postfix_str(f"classic, {views} views")
            t0 = time.perf_counter()
            res = classic(source, targets, K.float())
            elapsed = time.perf_counter() - t0
            per_target = (res.get("info") or {}).get("targets") or [{}] * n
            ok = torch.tensor([not bool(p.get("failed", False)) for p in per_target], dtype=torch.bool)
            err = errors_against_truth(res["R"], res["t"], res["depth"], R_gt, t_gt, depth_gt, valid=ok)
            note = None
            if res["failed"]:
                note = f"pose failed for {int((~ok).sum())} of {n} target(s), left out"
            rows.append(dict(views=views, method="classic", time=elapsed, note=note, **err))
            if bool(ok.any()):  # the network along the classic poses' epipolar lines (fmd infer --poses classic)
                T_c = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
                T_c[:, :3, :3], T_c[:, :3, 3] = res["R"].double(), res["t"].double()
                t0 = time.perf_counter()
                depth_c, flows_c, T_out = predict_views(model, source, targets, K, T_known=T_c, known=ok)
                elapsed = time.perf_counter() - t0 + res.get("info", {}).get("time_pose_s", 0.0)
                err = errors_against_truth(T_out[:, :3, :3], T_out[:, :3, 3], depth_c, R_gt, t_gt, depth_gt,
                                           flows=flows_c, flows_gt=sample["flow"][:n],
                                           flows_valid=sample["flow_valid"][:n])
                rows.append(dict(views=views, method="fmd+classic-pose", time=elapsed, **err))
            rng = inverse_depth_range(depth_gt)
            d = res["depth"].double()
            ok = (d > 0) & (depth_gt > 0)
            ratio = float((depth_gt[ok] / d[ok]).median()) if ok.any() else 1.0
            classic_png = color_from_inverse_depth(d * ratio, rng)
            extras["classic_depth_color.png"] = lambda path, img=classic_png: write_image(path, img)
            bar.update()

        def write_extras(tmp: Path, extras=extras) -> None:
            for name, write in extras.items():
                write(tmp / name)

        write_prediction(folder, source, K, depth, flows, T, targets=targets, source_name="source.png",
                         target_names=names, depth_gt=depth_gt, valid=valid, extra=write_extras,
                         summary={"warnings": warnings, **info})
    bar.close()
    weights = args.weights or "the shipped weights (fmnet/weights/fmd_default.pt)"
    _print_table(rows, f"fmd demo: synthetic scene seed {args.seed}, {size[0]}x{size[1]}, {weights}, "
                       f"on {device.type}")
    print(f"outputs: {out_root / 'views2'}/ and {out_root / 'views4'}/ (open summary.png); total "
          f"{time.perf_counter() - start:.0f} s")
    return 0
