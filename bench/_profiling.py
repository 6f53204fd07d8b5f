"""Shared measuring helpers of the benchmark scripts (imported as a sibling module: ``python bench/x.py``)."""

from __future__ import annotations

import torch

__all__ = ["cpu_peak_bytes"]


def cpu_peak_bytes(prof: torch.profiler.profile) -> int:
    """Peak of live torch CPU allocations recorded by a finished ``profile(profile_memory=True)``.

    Every ``[memory]`` record carries +bytes on allocation and -bytes on free; the running sum's maximum is the
    peak above what was live when profiling started.
    """
    records = [e for e in prof.profiler.kineto_results.events()
               if e.name() == "[memory]" and str(e.device_type()).endswith("CPU")]
    records.sort(key=lambda e: e.start_ns())
    cur = peak = 0
    for e in records:
        cur += e.nbytes()
        peak = max(peak, cur)
    return peak


def random_training_batch(batch: int, height: int, width: int, device) -> dict:
    """A fixed random training batch for timing steps (seed 0): images, K (f = 0.8 W), depth, flow, and the
    identity-rotation / unit-translation pose targets, all on ``device``."""
    g = torch.Generator().manual_seed(0)
    f = 0.8 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]]).expand(batch, 3, 3).clone()
    return {
        "K": K.to(device),
        "src": torch.rand(batch, 3, height, width, generator=g).to(device),
        "tgt": torch.rand(batch, 1, 3, height, width, generator=g).to(device),
        "gt_depth": (2 + torch.rand(batch, 1, height, width, generator=g)).to(device),
        "gt_flow": torch.randn(batch, 1, 2, height, width, generator=g).to(device),
        "zeros": torch.zeros(batch, 1, 3, device=device),
        "ones": torch.ones(batch, 1, 3, device=device),
    }
