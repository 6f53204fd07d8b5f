"""Depth maps on disk: float32 ``.npy``, ``.pfm`` and 16-bit PNG with the scale in its name and metadata.

Depth is the z-depth of the source camera; 0 marks an invalid pixel (never NaN on disk).

16-bit PNG: ``depth = value / divisor``. The divisor is a power of ten chosen so that the largest depth fits in
16 bits; it is written into the file name by the caller (``depth_div1000.png``) and into the PNG text chunks
``depth_divisor``, ``depth_unit`` and ``description``, which :func:`read_depth_png16` reads back.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "write_depth_npy",
    "write_pfm",
    "read_pfm",
    "depth_png16_divisor",
    "write_depth_png16",
    "read_depth_png16",
]

log = logging.getLogger(__name__)


def squeeze_leading(arr: np.ndarray) -> np.ndarray:
    """Drop leading size-1 axes down to 2-D: ``(1, 1, H, W)`` -> ``(H, W)``; ``(1, W)`` stays ``(1, W)``."""
    while arr.ndim > 2 and arr.shape[0] == 1:
        arr = arr[0]
    return arr


def _as_depth(depth, name: str = "depth") -> np.ndarray:
    arr = depth.detach().cpu().numpy() if hasattr(depth, "detach") else np.asarray(depth)
    arr = squeeze_leading(arr)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be (H, W) (or (1, H, W) / (1, 1, H, W)), got shape {np.shape(depth)}")
    arr = arr.astype(np.float32)
    return np.where(np.isfinite(arr) & (arr > 0), arr, np.float32(0.0))


def write_depth_npy(path: str | Path, depth) -> Path:
    """Write ``(H, W)`` float32 depth (non-finite or negative values stored as 0) to ``.npy``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, _as_depth(depth))
    return path


def write_pfm(path: str | Path, image) -> Path:
    """Write an ``(H, W)`` or ``(H, W, 3)`` float32 array as PFM (little endian, rows stored bottom to top).

    Args:
        path: output file.
        image: ``(H, W)`` (written as ``Pf``) or ``(H, W, 3)`` (``PF``) array or tensor.
    """
    arr = image.detach().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)
    arr = np.asarray(arr, dtype=np.float32)
    if arr.ndim != 2 and not (arr.ndim == 3 and arr.shape[2] == 3):
        arr = squeeze_leading(arr)
    if arr.ndim == 2:
        header = b"Pf"
    elif arr.ndim == 3 and arr.shape[2] == 3:
        header = b"PF"
    else:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {np.shape(image)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = arr.shape[:2]
    with open(path, "wb") as f:
        f.write(header + b"\n" + f"{w} {h}\n".encode() + b"-1.0\n")
        f.write(np.ascontiguousarray(arr[::-1]).astype("<f4").tobytes())
    return path


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file into an ``(H, W)`` or ``(H, W, 3)`` float32 array (top row first; RGB), with OpenCV.

    Raises:
        FileNotFoundError: missing file.
        ValueError: not a PFM file, or truncated.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PFM file {str(path)!r} does not exist")
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"{str(path)!r} is not a PFM file (header {kind[:10]!r})")
        dims = f.readline().split()
        scale_line = f.readline().strip()
        try:
            w, h = int(dims[0]), int(dims[1])
            float(scale_line)
        except (IndexError, ValueError):
            raise ValueError(f"{str(path)!r}: malformed PFM header") from None
        channels = 3 if kind == b"PF" else 1
        size = len(f.read())
    if size != 4 * w * h * channels:
        raise ValueError(f"{str(path)!r}: PFM holds {size // 4} values, header says {w}x{h}x{channels}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{str(path)!r}: OpenCV could not read the PFM file")
    if img.ndim == 3:
        img = img[..., ::-1]  # OpenCV's channel order is BGR
    return np.ascontiguousarray(img, dtype=np.float32)


def depth_png16_divisor(depth) -> int:
    """The largest power of ten ``d`` (1 to 10^6) with ``max(depth) * d <= 65535``."""
    arr = _as_depth(depth)
    top = float(arr.max()) if arr.size else 0.0
    divisor = 1
    while divisor < 10**6 and top * divisor * 10 <= 65535:
        divisor *= 10
    return divisor


def write_depth_png16(path: str | Path, depth, divisor: int | None = None, unit: str = "unit-length translation"
                      ) -> tuple[Path, int]:
    """Write depth as a 16-bit grayscale PNG: ``value = round(depth * divisor)``, 0 = invalid.

    Args:
        path: output ``.png`` path (put the divisor into the name, for example ``depth_div1000.png``).
        depth: ``(H, W)`` array or tensor.
        divisor: the scale; default :func:`depth_png16_divisor`. Depths above ``65535 / divisor`` are clipped (a
            warning).
        unit: what a depth of 1 means (``"metre"``), stored in the ``depth_unit`` text chunk.

    Returns:
        ``(path, divisor)``.
    """
    from PIL import Image, PngImagePlugin

    arr = _as_depth(depth)
    divisor = depth_png16_divisor(arr) if divisor is None else int(divisor)
    if divisor <= 0:
        raise ValueError(f"divisor must be a positive integer, got {divisor}")
    scaled = np.rint(arr.astype(np.float64) * divisor)
    if (scaled > 65535).any():
        log.warning("%s: %d depths above %g clipped to 65535", Path(path).name, int((scaled > 65535).sum()),
                    65535 / divisor)
    values = np.clip(scaled, 0, 65535).astype(np.uint16)
    info = PngImagePlugin.PngInfo()
    info.add_text("depth_divisor", str(divisor))
    info.add_text("depth_unit", unit)
    info.add_text("description", f"z-depth of the source camera = value / {divisor} ({unit}); 0 = invalid")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(values).save(path, pnginfo=info)
    return path, divisor


def read_depth_png16(path: str | Path, divisor: int | None = None) -> tuple[np.ndarray, int]:
    """Read a 16-bit depth PNG written by :func:`write_depth_png16` (or any 16-bit depth PNG).

    Args:
        path: the PNG.
        divisor: overrides the one stored in the file (``depth_divisor`` chunk, else ``div<N>`` in the name).

    Returns:
        ``(depth, divisor)``: ``(H, W)`` float32 depth, 0 where invalid.

    Raises:
        FileNotFoundError: missing file.
        ValueError: not a 16-bit single-channel PNG, or no divisor anywhere.
    """
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth PNG {str(path)!r} does not exist")
    with Image.open(path) as im:
        text = dict(getattr(im, "text", {}) or {})
        values = np.array(im)
    if values.dtype not in (np.uint16, np.int32) or values.ndim != 2:
        raise ValueError(f"{str(path)!r} is not a 16-bit single-channel PNG (dtype {values.dtype}, shape "
                         f"{values.shape})")
    if divisor is None:
        if "depth_divisor" in text:
            divisor = int(text["depth_divisor"])
        else:
            match = re.search(r"div(\d+)", path.stem)
            if match is None:
                raise ValueError(f"{str(path)!r} names no depth divisor (no 'depth_divisor' text chunk, no "
                                 "'div<N>' in the name); pass divisor=")
            divisor = int(match.group(1))
    return values.astype(np.float32) / np.float32(divisor), divisor
