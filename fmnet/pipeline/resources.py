"""What a run needs from the machine: a device, enough memory, a writable output folder.

All three are checked before the model loads, so that a run that cannot finish stops before anything is written.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

__all__ = ["resolve_device", "estimate_memory", "memory_available", "check_memory", "check_output_folder"]

_BYTES_PER_NET_PIXEL = (600, 900)  # predict's peak memory per network pixel: (fixed, per target), small preset x1.7
_BYTES_PER_OUT_PIXEL = (40, 40)  # the full-resolution outputs: (fixed, per target)


def resolve_device(name: str | torch.device | None) -> torch.device:
    """The device of a ``--device`` value.

    Args:
        name: ``None`` / ``"auto"`` (CUDA when available, else the CPU), ``"cpu"``, ``"cuda"``, ``"cuda:N"``.

    Raises:
        ValueError: another name, or CUDA without a CUDA device.
    """
    if isinstance(name, torch.device):
        name = str(name)
    if name in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda") and not str(name).startswith("cuda:"):
        raise ValueError(f"--device must be cpu or cuda, got {name!r}")
    if str(name).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: no CUDA device available (use --device cpu)")
    return torch.device(name)


def memory_available(device: torch.device) -> int | None:
    """Bytes free for the computation: CUDA's free memory, or ``MemAvailable`` of /proc/meminfo (None: unknown)."""
    if device.type == "cuda":
        try:
            return int(torch.cuda.mem_get_info(device)[0])
        except Exception:  # noqa: BLE001 - no estimate then
            return None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def estimate_memory(net_size: tuple[int, int], image_size: tuple[int, int], targets: int) -> int:
    """Rough peak bytes of one source.

    Args:
        net_size: ``(w, h)`` the network runs at (measured for the small preset, with margin).
        image_size: ``(W, H)`` of the full-resolution outputs.
        targets: targets of the source.

    Returns:
        Bytes.
    """
    net = net_size[0] * net_size[1] * (_BYTES_PER_NET_PIXEL[0] + _BYTES_PER_NET_PIXEL[1] * targets)
    out = image_size[0] * image_size[1] * (_BYTES_PER_OUT_PIXEL[0] + _BYTES_PER_OUT_PIXEL[1] * targets)
    return int(net + out)


def check_memory(net_size: tuple[int, int], image_size: tuple[int, int], targets: int,
                 device: torch.device) -> None:
    """Refuse a network size whose :func:`estimate_memory` exceeds the free memory of ``device``.

    Raises:
        ValueError: naming the size, the estimate and the free memory.
    """
    need = estimate_memory(net_size, image_size, targets)
    free = memory_available(device)
    if free is not None and need > free:
        raise ValueError(f"--size {net_size[0]}x{net_size[1]} with {targets} target(s) needs about "
                         f"{need / 2**30:.1f} GiB, more than the {free / 2**30:.1f} GiB free on {device.type}; "
                         "use a smaller --size (the default is about the training resolution)")


def check_output_folder(out: str | Path) -> Path:
    """Create ``out`` if needed, check that this process can create files in it, and recover what killed runs
    left there (:func:`fmnet.io.recover_interrupted`: an earlier result moved aside is restored, unfinished
    temporary folders are removed).

    Returns:
        ``out`` as a Path.

    Raises:
        ValueError: ``out`` is a file, or not a writable folder (one line naming it).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = Path(tempfile.mkdtemp(prefix=".fmd-write-test-", dir=out))
        probe.rmdir()
    except OSError as exc:
        raise ValueError(f"--out {str(out)!r} is not a writable folder ({exc.strerror or exc})") from None
    from fmnet.io import recover_interrupted

    recover_interrupted(out)
    return out
