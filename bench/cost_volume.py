"""Benchmark: epipolar (45 / 21 samples) vs window (81) cost volumes, forward/backward time and peak memory.

Sizes are the level-1 (160x128) and level-2 (80x64) feature maps of a 320x256 input, with the paper's channel
counts (16 at level 1, 32 at level 2) and C = 96. Each row times the full differentiable path the network uses
(grid construction from flow and pose, sampling, correlation) and its backward pass with gradients w.r.t. both
feature maps, the flow and the pose (axis-angle r, t).

Memory (``peak MiB``) is the peak of the memory allocated by torch during forward + backward above what was
allocated before (inputs excluded):
- on CUDA: ``torch.cuda.max_memory_allocated`` after ``reset_peak_memory_stats``;
- on CPU: the running sum of the allocation/free events recorded by ``torch.profiler`` with
  ``profile_memory=True`` (the ``[memory]`` events), whose maximum is the peak of live torch CPU tensors.
``saved MiB`` is the size of the tensors autograd keeps for backward (``saved_tensors_hooks``). The ``dense``
rows are a naive reference that samples all D positions at once (materialising ``(B, C, D, H, W)``), shown to
make the memory difference visible.

Usage:
    python bench/cost_volume.py                 # full table (CPU: about 10 minutes on a busy 2-core machine)
    python bench/cost_volume.py --quick         # level 2 only, 1 repeat
    python bench/cost_volume.py --device cuda   # on a GPU
"""

from __future__ import annotations

import argparse
import time
from typing import Callable, Dict, Optional, Tuple

import torch
import torch.nn.functional as nnf
from tqdm import tqdm

import fmgeo
from _profiling import cpu_peak_bytes


def _scene(B: int, C: int, H: int, W: int, device: torch.device, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    f = 4.0 * W / 5
    K = torch.tensor([[[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]]]).expand(B, 3, 3)
    r = 0.05 * torch.randn(B, 3, generator=g)
    t = torch.nn.functional.normalize(torch.randn(B, 3, generator=g), dim=-1)
    depth = 2 + 8 * torch.rand(B, 1, H, W, generator=g)
    flow = fmgeo.rigid_flow(depth, K, fmgeo.axis_angle_to_matrix(r), t) + torch.randn(B, 2, H, W, generator=g)
    f_src = torch.randn(B, C, H, W, generator=g)
    f_tgt = torch.randn(B, C, H, W, generator=g)
    return [x.to(device) for x in (K, r, t, flow, f_src, f_tgt)]


def _dense_epipolar(f_src, f_tgt, flow, F, h_max, v_max):
    grid = fmgeo.epipolar_grid(flow, F, h_max, v_max)
    B, D, H, W, _ = grid.shape
    g = fmgeo.normalize_pixels(grid, H, W).reshape(B, D * H, W, 2)
    s = nnf.grid_sample(f_tgt, g, align_corners=True).view(B, -1, D, H, W)
    return (s * f_src.unsqueeze(2)).mean(1)


def _make_fn(kind: str, samples: int, chunk: Optional[int]) -> Callable:
    hv = {45: (4, 2), 21: (3, 1)}

    def fn(K, r, t, flow, f_src, f_tgt):
        if kind == "window":
            return fmgeo.window_cost_volume(f_src, f_tgt, flow, 4, chunk=chunk)
        F = fmgeo.fundamental_from_pose(K, K, fmgeo.axis_angle_to_matrix(r), t)
        h, v = hv[samples]
        if kind == "dense":
            return _dense_epipolar(f_src, f_tgt, flow, F, h, v)
        return fmgeo.epipolar_cost_volume(f_src, f_tgt, flow, F, h, v, chunk=chunk)

    return fn


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _cpu_peak_bytes(run: Callable[[], None]) -> int:
    """Peak of live torch CPU allocations during ``run`` (above the start), from the profiler's raw
    allocation/free records (every ``[memory]`` record carries +bytes on allocation and -bytes on free)."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], profile_memory=True) as prof:
        run()
    return cpu_peak_bytes(prof)


def measure(kind: str, samples: int, B: int, C: int, H: int, W: int, device: torch.device, repeats: int,
            chunk: Optional[int]) -> Dict[str, float]:
    inputs = _scene(B, C, H, W, device)
    K = inputs[0]
    fn = _make_fn(kind, samples, chunk)

    def leaves():
        return [K] + [x.clone().requires_grad_() for x in inputs[1:]]

    def fwd_bwd() -> Tuple[float, float]:
        args = leaves()
        _sync(device)
        t0 = time.perf_counter()
        out = fn(*args)
        _sync(device)
        t1 = time.perf_counter()
        out.backward(torch.ones_like(out))
        _sync(device)
        return (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3

    fwd_bwd()  # warm-up
    times = [fwd_bwd() for _ in range(repeats)]
    fwd = min(a for a, _ in times)
    bwd = min(b for _, b in times)

    saved: Dict[Tuple[int, Tuple[int, ...]], int] = {}

    def pack(x):  # the same tensor can be packed more than once: count each storage view once
        saved[(x.data_ptr(), tuple(x.shape))] = x.numel() * x.element_size()
        return x

    args = leaves()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda x: x):
        out = fn(*args)
    del out, args

    def run():
        a = leaves()
        o = fn(*a)
        o.backward(torch.ones_like(o))

    if device.type == "cuda":
        torch.cuda.synchronize(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        run()
        torch.cuda.synchronize(device)
        peak = torch.cuda.max_memory_allocated(device) - base
    else:
        peak = _cpu_peak_bytes(run)
    return {"fwd_ms": fwd, "bwd_ms": bwd, "peak_mib": peak / 2**20, "saved_mib": sum(saved.values()) / 2**20}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats (the minimum is reported)")
    parser.add_argument("--chunk", type=int, default=None,
                        help="grid positions sampled at once (default: fmgeo.default_chunk(D, C))")
    parser.add_argument("--rounds", type=int, default=2,
                        help="passes over the whole table; each row reports its minimum over the passes")
    parser.add_argument("--quick", action="store_true", help="level 2 only, one repeat, one round")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--no-dense", action="store_true", help="skip the naive dense reference rows")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (default 1: stable timings on a shared machine; 0 = torch default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    levels = [("L2 80x64", 80, 64, (32, 96))] if args.quick else [
        ("L1 160x128", 160, 128, (16, 96)), ("L2 80x64", 80, 64, (32, 96))]
    repeats = 1 if args.quick else args.repeats
    if args.quick:
        args.rounds = 1
    rows = [("epipolar", 45), ("epipolar", 21), ("window", 81)] + ([] if args.no_dense else [("dense", 45)])
    print(f"device={device} threads={torch.get_num_threads()} batch={args.batch} chunk={args.chunk} "
          f"repeats={repeats} rounds={args.rounds} torch={torch.__version__}")
    header = (f"{'level':<11} {'C':>3} {'volume':<13} {'fwd ms':>8} {'bwd ms':>8} {'peak MiB':>9} {'saved MiB':>9}"
              f" {'fwd/win':>7} {'bwd/win':>7} {'mem/win':>7}")
    print(header)
    print("-" * len(header))
    configs = [(name, W, H, C) for name, W, H, channels in levels for C in channels]
    res: Dict[Tuple[str, int, str, int], Dict[str, float]] = {}
    jobs = [(name, W, H, C, kind, D) for _ in range(args.rounds) for name, W, H, C in configs for kind, D in rows]
    # Rounds interleave the rows, so a load spike on a shared machine spoils at most one round of a row.
    for name, W, H, C, kind, D in tqdm(jobs, desc="cost volumes", disable=args.quiet, leave=False):
        r = measure(kind, D, args.batch, C, H, W, device, repeats, args.chunk)
        key = (name, C, kind, D)
        res[key] = r if key not in res else {k: min(v, res[key][k]) for k, v in r.items()}
    for name, W, H, C in configs:
        win = res[(name, C, "window", 81)]
        for kind, D in rows:
            r = res[(name, C, kind, D)]
            label = f"{kind} {D}"
            print(f"{name:<11} {C:>3} {label:<13} {r['fwd_ms']:>8.1f} {r['bwd_ms']:>8.1f} "
                  f"{r['peak_mib']:>9.1f} {r['saved_mib']:>9.1f} {r['fwd_ms'] / win['fwd_ms']:>7.2f} "
                  f"{r['bwd_ms'] / win['bwd_ms']:>7.2f} {r['peak_mib'] / win['peak_mib']:>7.2f}")

if __name__ == "__main__":
    main()
