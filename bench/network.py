"""Benchmark: the FMD networks at 320x256: parameters, forward time, peak memory, cost-volume share, N views.

For each preset (``paper``, ``small``) and for ``joint=True`` vs the ``joint=False`` ablation side by side, with
N = 1, 2, 4, 6 targets (batch 1, ``predict``-style inference: eval mode, no grad):

- ``fwd ms``: median time of ``FMD.forward`` over ``--reps`` runs after one warm-up (wall clock, or with
  ``--clock cpu`` this process's CPU time, for single-thread runs on a shared machine);
- ``peak MiB``: peak of live torch allocations during one forward above what was allocated before (CUDA:
  ``max_memory_allocated``; CPU: running sum of the profiler's raw ``[memory]`` allocation/free records);
- ``cv %``: share of the forward's time inside the cost volumes (the ``fmd.cost_volume.*`` ``record_function``
  labels of :mod:`fmnet.flow_motion`, which include F, the epipolar regularisation and the sampling), measured in
  one profiled forward; ``cv l2+l1 ms``: the level-2 and level-1 cost volumes alone (epipolar 45 / 21 samples with
  ``joint``, 81-sample windows without), as their share of the profiled forward times ``fwd ms``;
- ``N x 2-view ms``: N separate two-view calls (N times the N = 1 time), against one call with N targets, and
  their ratio (``< 1``: the shared source features and the batched targets pay off).

A last table times forward + backward of the full training loss inputs (``--train-size``, batch 4, N = 1) for the
``small`` preset, the figure the training configuration is sized from.

Usage:
    python bench/network.py                   # CPU, both presets (about 3 minutes on 2 cores)
    python bench/network.py --presets small --views 1 2 --reps 1
    python bench/network.py --threads 1 --clock cpu   # the figures in docs/performance.md (shared 2-core CPU)
    python bench/network.py --device cuda
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable, Dict, List

import torch

import fmgeo
from _profiling import cpu_peak_bytes
from fmnet.config import PRESETS
from fmnet.model import FMD


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _inputs(B: int, N: int, H: int, W: int, device: torch.device, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * W
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]]).expand(B, 3, 3).clone()
    src = torch.rand(B, 3, H, W, generator=g)
    tgt = torch.rand(B, N, 3, H, W, generator=g)
    return src.to(device), tgt.to(device), K.to(device)


_CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}
_clock = time.perf_counter


def _timed(run: Callable[[], None], device: torch.device, reps: int) -> float:
    run()
    _sync(device)
    times = []
    for _ in range(reps):
        t0 = _clock()
        run()
        _sync(device)
        times.append(_clock() - t0)
    return 1000 * statistics.median(times)


def _profiled(run: Callable[[], None], device: torch.device) -> Dict[str, float]:
    """One profiled run: cost-volume times (``fmd.cost_volume.*`` labels) and peak memory in MiB."""
    acts = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        acts.append(torch.profiler.ProfilerActivity.CUDA)
        _sync(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
    with torch.profiler.profile(activities=acts, profile_memory=device.type == "cpu") as prof:
        with torch.profiler.record_function("fmd.forward"):
            run()
        _sync(device)
    out = {"total": 0.0, "cv": 0.0, "cv12": 0.0}
    for e in prof.key_averages():
        ms = (e.device_time_total if device.type == "cuda" and e.device_time_total > 0 else e.cpu_time_total) / 1e3
        if e.key == "fmd.forward":
            out["total"] = ms
        elif e.key.startswith("fmd.cost_volume."):
            out["cv"] += ms
            if e.key.endswith((".l1", ".l2")):
                out["cv12"] += ms
    if device.type == "cuda":
        out["mib"] = (torch.cuda.max_memory_allocated(device) - base) / 2**20
    else:
        out["mib"] = cpu_peak_bytes(prof) / 2**20
    return out


def bench_inference(preset: str, views: List[int], size, device: torch.device, reps: int) -> List[Dict]:
    W, H = size
    rows = []
    for joint in (True, False):
        torch.manual_seed(0)
        model = FMD(PRESETS[preset](joint=joint)).to(device).eval()
        n_params = model.num_parameters()
        single = None
        for N in views:
            src, tgt, K = _inputs(1, N, H, W, device)

            def run():
                with torch.no_grad():
                    model(src, tgt, K)

            ms = _timed(run, device, reps)
            if N == 1:
                single = ms
            cv = _profiled(run, device)
            rows.append({"preset": preset, "joint": joint, "N": N, "params": n_params, "ms": ms,
                         "mib": cv["mib"], "cv_share": 100 * cv["cv"] / max(cv["total"], 1e-9),
                         "cv12": ms * cv["cv12"] / max(cv["total"], 1e-9), "separate": None if single is None else N * single})
    return rows


def bench_train(size, device: torch.device, reps: int, batch: int = 4) -> Dict:
    W, H = size
    torch.manual_seed(0)
    model = FMD(PRESETS["small"]()).to(device).train()
    src, tgt, K = _inputs(batch, 1, H, W, device)
    gt_depth = (2 + torch.rand(batch, 1, H, W)).to(device)
    gt_flow = torch.randn(batch, 1, 2, H, W).to(device)

    def run():
        out = model(src, tgt, K)
        loss = (fmgeo.flow_loss(out["flows"], gt_flow)
                + fmgeo.motion_loss(out["rotations"], out["translations"], torch.zeros(batch, 1, 3, device=device),
                                    torch.ones(batch, 1, 3, device=device))
                + fmgeo.scale_invariant_depth_loss(out["log_depths"], gt_depth)
                + fmgeo.depth_gradient_loss(out["log_depths"], gt_depth))
        model.zero_grad(set_to_none=True)
        loss.backward()

    def run_fwd():
        model(src, tgt, K)

    return {"fwd_bwd": _timed(run, device, reps), "fwd": _timed(run_fwd, device, reps),
            "params": model.num_parameters()}


def _size(text: str):
    w, h = text.lower().split("x")
    return int(w), int(h)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["paper", "small"], choices=sorted(PRESETS))
    ap.add_argument("--views", nargs="+", type=int, default=[1, 2, 4, 6])
    ap.add_argument("--size", type=_size, default=(320, 256), help="WxH of the inference rows (default 320x256)")
    ap.add_argument("--train-size", type=_size, default=(256, 192), help="WxH of the training row (256x192)")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--clock", choices=sorted(_CLOCK), default="wall",
                    help="wall time, or this process's CPU time (with --threads 1 on a shared CPU: the time on "
                         "one free core, immune to other processes)")
    ap.add_argument("--no-train", action="store_true", help="skip the forward+backward row")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.clock == "cpu" and device.type == "cuda":
        ap.error("--clock cpu is for CPU runs")
    global _clock
    _clock = _CLOCK[args.clock]
    views = sorted(set(args.views) | {1})
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"# FMD network benchmark: {args.size[0]}x{args.size[1]}, batch 1, eval/no-grad, {name}, "
          f"torch {torch.__version__}, {args.clock} clock, median of {args.reps}")
    print()
    print("| preset | params (joint / no-joint) | N | fwd ms joint | fwd ms joint=False | peak MiB joint | "
          "peak MiB joint=False | cv % joint | cv % joint=False | cv l2+l1 ms joint | cv l2+l1 ms joint=False | "
          "N x 2-view ms (joint) | 1 call / N calls |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for preset in args.presets:
        rows = bench_inference(preset, views, args.size, device, args.reps)
        by = {(r["joint"], r["N"]): r for r in rows}
        for N in views:
            a, b = by[(True, N)], by[(False, N)]
            sep = f"{a['separate']:.0f}" if N > 1 else "-"
            ratio = f"{a['ms'] / a['separate']:.2f}" if N > 1 else "-"
            print(f"| {preset} | {a['params'] / 1e6:.2f}M / {b['params'] / 1e6:.2f}M | {N} | {a['ms']:.0f} | "
                  f"{b['ms']:.0f} | {a['mib']:.0f} | {b['mib']:.0f} | {a['cv_share']:.0f} | {b['cv_share']:.0f} | "
                  f"{a['cv12']:.1f} | {b['cv12']:.1f} | {sep} | {ratio} |", flush=True)
    if not args.no_train:
        t = bench_train(args.train_size, device, args.reps)
        print()
        print(f"| training step (small preset, {args.train_size[0]}x{args.train_size[1]}, batch 4, N = 1) | "
              "params | forward ms | forward + backward ms |")
        print("|---|---|---|---|")
        print(f"| full loss (flow + motion + depth + gradient) | {t['params'] / 1e6:.2f}M | {t['fwd']:.0f} | "
              f"{t['fwd_bwd']:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
