"""File readers shared by the loaders, with clear errors for missing or unreadable files."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence, Tuple, Union

import cv2
import numpy as np

from fmnet.io.images import decode_image, read_image

__all__ = ["read_rgb", "decode_rgb", "read_depth_png", "read_matrix", "check_pose_matrix"]

PathLike = Union[str, Path]


def _exists(path: PathLike, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    return p


def decode_rgb(data: Union[bytes, np.ndarray], what: str = "image") -> np.ndarray:
    """Decode encoded image bytes (PNG, JPEG, WebP, ...) to RGB float32 (H, W, 3) in [0, 1]
    (:func:`fmnet.io.images.decode_image`: the same rules as every image fmd reads)."""
    return decode_image(data, what)


def read_rgb(path: PathLike) -> np.ndarray:
    """Read an image file as RGB float32 (H, W, 3) in [0, 1] (:func:`fmnet.io.images.read_image`)."""
    p = _exists(path, "image")
    return read_image(p)


def read_depth_png(path: PathLike, scale: float, invalid: Sequence[int] = (0, 65535)) -> np.ndarray:
    """Read a 16-bit depth PNG as metres (value / scale), invalid values -> 0.

    Args:
        path: the PNG.
        scale: raw units per metre (TUM 5000, 7-Scenes/ScanNet 1000).
        invalid: raw values meaning "no depth".

    Returns:
        (H, W) float32 depth in metres.
    """
    p = _exists(path, "depth image")
    raw = cv2.imread(str(p), cv2.IMREAD_ANYDEPTH)
    if raw is None:
        raise ValueError(f"depth image {p} cannot be read")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise ValueError(f"depth image {p} must be a single-channel 16-bit PNG, got dtype {raw.dtype}, "
                         f"shape {raw.shape}")
    bad = np.isin(raw, np.asarray(invalid, dtype=raw.dtype))
    return np.where(bad, 0.0, raw.astype(np.float32) / scale).astype(np.float32)


def read_matrix(path: PathLike, shape: Tuple[int, int]) -> np.ndarray:
    """Read a whitespace-separated text matrix (e.g. a 4x4 pose or 3x3 K) of exactly ``shape``."""
    p = _exists(path, "matrix file")
    try:
        m = np.loadtxt(str(p), dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{p}: cannot parse a {shape[0]}x{shape[1]} matrix ({exc})") from None
    if m.shape != tuple(shape):
        if m.size == shape[0] * shape[1]:
            m = m.reshape(shape)
        else:
            raise ValueError(f"{p}: expected a {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m


def check_pose_matrix(T: np.ndarray, what: str, tol: float = 1e-2) -> np.ndarray:
    """Check a rigid 4x4 pose read from a file and return it with R snapped to the nearest rotation.

    Raises ValueError unless ``T`` is finite, its last row is ``[0, 0, 0, 1]`` and ``R^T R = I``, ``det R = 1``
    within ``tol`` (text files store a few digits: 7-Scenes poses deviate by ~1e-3). The returned R is the
    SVD projection onto SO(3), so relative poses computed from it are exact rotations.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{what}: pose must be 4x4, got {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{what}: pose has non-finite values")
    R = T[:3, :3]
    orth = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(abs(np.linalg.det(R) - 1))
    if orth > tol or det > tol:
        raise ValueError(f"{what}: rotation is not a rotation matrix: max |R^T R - I| = {orth:.3g}, "
                         f"|det R - 1| = {det:.3g} (tolerance {tol:g})")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise ValueError(f"{what}: last pose row must be [0 0 0 1], got {T[3]}")
    u, _, vt = np.linalg.svd(R)
    out = T.copy()
    out[:3, :3] = u @ vt
    return out
