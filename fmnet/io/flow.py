"""Optical flow on disk: Middlebury ``.flo`` files and colour-wheel PNGs.

Flow ``w`` maps a source pixel ``x`` to ``x + w(x)`` in the target, in pixels; channel 0 is the u (column)
displacement, channel 1 the v (row) displacement. Arrays here are ``(H, W, 2)``; ``(2, H, W)`` tensors are
accepted and transposed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = ["write_flo", "read_flo", "color_from_flow", "write_flow_png"]

_FLO_TAG = 202021.25


def _as_flow(flow, name: str = "flow") -> np.ndarray:
    arr = flow.detach().cpu().numpy() if hasattr(flow, "detach") else np.asarray(flow)
    if arr.ndim == 3 and arr.shape[0] == 2 and arr.shape[2] != 2:
        arr = np.moveaxis(arr, 0, -1)
    if arr.ndim != 3 or arr.shape[2] != 2:
        raise ValueError(f"{name} must be (H, W, 2) or (2, H, W), got shape {np.shape(flow)}")
    return arr.astype(np.float32)


def write_flo(path: str | Path, flow) -> Path:
    """Write flow as a Middlebury ``.flo`` file (tag 202021.25, int32 width and height, float32 u,v pairs), with
    OpenCV's ``cv2.writeOpticalFlow``.

    Args:
        path: output file.
        flow: ``(H, W, 2)`` array or ``(2, H, W)`` tensor in pixels. Non-finite values are written as 0.

    Raises:
        OSError: OpenCV could not write the file.
    """
    arr = _as_flow(flow)
    arr = np.ascontiguousarray(np.where(np.isfinite(arr), arr, np.float32(0.0)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.writeOpticalFlow(str(path), arr):
        raise OSError(f"could not write the flow file {str(path)!r}")
    return path


def read_flo(path: str | Path) -> np.ndarray:
    """Read a Middlebury ``.flo`` file into an ``(H, W, 2)`` float32 array (OpenCV's ``cv2.readOpticalFlow``).

    Raises:
        FileNotFoundError: missing file.
        ValueError: wrong magic number or truncated data.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"flow file {str(path)!r} does not exist")
    with open(path, "rb") as f:
        head = f.read(12)
    if len(head) < 12 or np.frombuffer(head[:4], "<f4")[0] != np.float32(_FLO_TAG):
        raise ValueError(f"{str(path)!r} is not a .flo file (bad magic number)")
    w, h = (int(v) for v in np.frombuffer(head[4:12], "<i4"))
    if w <= 0 or h <= 0 or path.stat().st_size != 12 + 8 * w * h:
        raise ValueError(f"{str(path)!r}: .flo holds {(path.stat().st_size - 12) // 4} values, header says "
                         f"{w}x{h}x2")
    flow = cv2.readOpticalFlow(str(path))
    if flow is None:
        raise ValueError(f"{str(path)!r}: OpenCV could not read the .flo file")
    return np.asarray(flow, dtype=np.float32)


def _color_wheel() -> np.ndarray:
    """The Middlebury colour wheel (Baker et al. 2011): 55 RGB colours, red -> yellow -> green -> cyan -> blue
    -> magenta."""
    segments = [(15, (255, 0, 0), (255, 255, 0)), (6, (255, 255, 0), (0, 255, 0)), (4, (0, 255, 0), (0, 255, 255)),
                (11, (0, 255, 255), (0, 0, 255)), (13, (0, 0, 255), (255, 0, 255)), (6, (255, 0, 255), (255, 0, 0))]
    rows = []
    for n, start, end in segments:
        t = np.arange(n, dtype=np.float64)[:, None] / n
        rows.append(np.array(start, np.float64) * (1 - t) + np.array(end, np.float64) * t)
    return np.concatenate(rows) / 255.0


def color_from_flow(flow, max_magnitude: float | None = None) -> np.ndarray:
    """Colour-code flow with the Middlebury wheel: hue = direction, saturation = magnitude / ``max_magnitude``.

    Args:
        flow: ``(H, W, 2)`` array or ``(2, H, W)`` tensor in pixels.
        max_magnitude: the magnitude shown fully saturated; default the largest finite magnitude in ``flow``.

    Returns:
        ``(H, W, 3)`` uint8 RGB; zero flow is white, non-finite flow black.
    """
    arr = _as_flow(flow).astype(np.float64)
    finite = np.isfinite(arr).all(axis=2)
    u = np.where(finite, arr[..., 0], 0.0)
    v = np.where(finite, arr[..., 1], 0.0)
    mag = np.hypot(u, v)
    if max_magnitude is None:
        max_magnitude = float(mag.max()) if mag.size else 0.0
    rad = mag / max(float(max_magnitude), 1e-9)
    wheel = _color_wheel()
    ncols = wheel.shape[0]
    angle = np.arctan2(-v, -u) / np.pi
    fk = (angle + 1.0) / 2.0 * (ncols - 1)
    k0 = np.floor(fk).astype(np.int64) % ncols
    k1 = (k0 + 1) % ncols
    f = (fk - np.floor(fk))[..., None]
    col = (1 - f) * wheel[k0] + f * wheel[k1]
    inside = (rad <= 1.0)[..., None]
    r = np.minimum(rad, 1.0)[..., None]
    col = np.where(inside, 1 - r * (1 - col), col * 0.75)
    col[~finite] = 0.0
    return (np.clip(col, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def write_flow_png(path: str | Path, flow, max_magnitude: float | None = None) -> Path:
    """Write :func:`color_from_flow` of ``flow`` as an RGB PNG."""
    from fmnet.io.images import write_image

    return write_image(path, color_from_flow(flow, max_magnitude))
