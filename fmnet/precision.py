"""Numerical precision of inference and training: ``fp32``, ``bf16`` (autocast) or ``auto``, and CPU detection.

``bf16`` runs the networks under ``torch.autocast`` in bfloat16 (the convolutions through oneDNN, which uses the
AMX units of CPUs that have them, or the tensor cores of a GPU), while fmgeo keeps the geometry in float32 (see
fmgeo/_amp.py). ``auto`` chooses bf16 only where the hardware runs it natively and falls back to fp32 otherwise,
saying so in a log line:

- CPU: bf16 when oneDNN reports bf16 support (``torch.ops.mkldnn._is_mkldnn_bf16_supported()``) *and* the CPU has
  bf16 instructions: AMX tiles (``amx_bf16`` in ``/proc/cpuinfo``) or AVX-512-BF16 (``avx512_bf16``; on an AMD EPYC
  Zen 4 without AMX, one thread: predict 320x256 0.72x and a training step 0.67x of the fp32 time, depth within a
  median 1.7% of fp32, docs/performance.md "bf16 on AVX-512-BF16 without AMX"); CPUs with neither emulate bf16
  very slowly (on an AMD EPYC with AVX2 only: predict 41x and a training step 9.7x the fp32 time);
- CUDA: bf16 when ``torch.cuda.is_bf16_supported()`` (Ampere and later), else fp32.

The choice of the defaults is measured in docs/performance.md (bench/precision.py): on an AMX CPU bf16 keeps the
depth within 0.3% (median |log ratio|) of fp32 and is faster; ``FMD.predict`` (since 2026-12-25; before: ``fp32``),
``fmd infer``, ``fmd reconstruct`` and ``fmd demo`` default to ``auto``, ``fmd eval`` and ``fmd compare`` to ``fp32``
(the published tables, bit-for-bit); ``precision="fp32"`` gives results that do not depend on the CPU.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import platform
from pathlib import Path
from typing import Any

import torch

__all__ = ["PRECISIONS", "cpu_capabilities", "bf16_native", "resolve_precision", "autocast", "amp_dtype"]

log = logging.getLogger(__name__)

PRECISIONS = ("fp32", "bf16", "auto")

_LOGGED: set[tuple[str, str, str]] = set()  # the "auto" choices already logged at INFO


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mkldnn_bf16() -> bool:
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


@functools.lru_cache(maxsize=1)
def cpu_capabilities() -> dict[str, Any]:
    """What this CPU offers for low precision: model name, ``avx512f``, ``avx512_bf16``, ``amx_bf16``,
    ``amx_fp16`` (from ``/proc/cpuinfo``; False where it cannot be read), oneDNN's bf16 support, torch threads."""
    flags = _cpu_flags()
    return {
        "cpu": _cpu_model(),
        "avx512f": "avx512f" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "amx_bf16": "amx_bf16" in flags,
        "amx_fp16": "amx_fp16" in flags,
        "mkldnn_bf16": _mkldnn_bf16(),
        "threads": torch.get_num_threads(),
    }


def bf16_native(device: str | torch.device = "cpu") -> tuple[bool, str]:
    """Whether ``device`` runs bf16 natively, and why (for the log line)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        ok = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
        return ok, ("CUDA bf16 supported" if ok else "this GPU has no native bf16")
    if dev.type != "cpu":
        return False, f"no bf16 policy for device type {dev.type!r}"
    caps = cpu_capabilities()
    if not caps["mkldnn_bf16"]:
        return False, "oneDNN reports no bf16 support on this CPU"
    if caps["amx_bf16"]:
        return True, "AMX bf16 available"
    if caps["avx512_bf16"]:
        return True, "AVX-512-BF16 available (no AMX)"
    return False, ("this CPU has neither AMX nor AVX-512 bf16 instructions (amx_bf16, avx512_bf16 missing from "
                   "/proc/cpuinfo)")


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """``"fp32"`` or ``"bf16"`` for ``precision`` in :data:`PRECISIONS` on ``device``.

    ``auto`` gives bf16 where :func:`bf16_native` and fp32 otherwise (logged at INFO the first time, then at DEBUG). An explicit ``bf16`` is
    honoured everywhere (autocast emulates it where the hardware lacks it), with a warning where that is slow.

    Raises:
        ValueError: an unknown precision.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "fp32":
        return "fp32"
    ok, why = bf16_native(device)
    if precision == "bf16":
        if not ok:
            log.warning("precision bf16 on %s: %s; it runs emulated, which was measured 41x slower than fp32 for "
                        "predict on an AVX2-only CPU (docs/performance.md): use 'auto' or 'fp32'", device, why)
        return "bf16"
    choice = "bf16" if ok else "fp32"
    key = (torch.device(device).type, choice, why)
    # INFO the first time (FMD.predict resolves "auto" on every call: a sequence would repeat it), then DEBUG
    log.log(logging.DEBUG if key in _LOGGED else logging.INFO, "precision auto on %s: %s (%s)", *key)
    _LOGGED.add(key)
    return choice


def amp_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of a resolved precision (``None`` for fp32); ``"fp16"`` (CUDA training) too."""
    return {"fp32": None, "none": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]


def autocast(precision: str, device: str | torch.device) -> contextlib.AbstractContextManager:
    """``torch.autocast`` for a resolved precision (``fp32``/``none``: a null context)."""
    dtype = amp_dtype(precision)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=dtype)
