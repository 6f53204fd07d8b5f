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
