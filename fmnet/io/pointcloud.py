"""Coloured point clouds: back-projecting a depth map and binary little-endian PLY files.

The PLY layout is ``float x, y, z`` then ``uchar red, green, blue`` per vertex, in the source camera frame
(x right, y down, z forward; units of the depth), which MeshLab, CloudCompare and Open3D read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from fmnet.io.depth import squeeze_leading

__all__ = ["points_from_depth", "write_ply", "read_ply"]


def points_from_depth(depth, K, image=None) -> tuple[np.ndarray, np.ndarray]:
    """The camera-frame points and colours of the valid pixels (finite depth > 0) of a depth map.

    Args:
        depth: ``(H, W)`` (or ``(1, H, W)``) z-depth, array or tensor; 0 = invalid.
        K: ``(3, 3)`` intrinsics of the depth map's pixels.
        image: ``(H, W, 3)`` uint8 or float ``[0, 1]`` RGB array, or ``(3, H, W)`` tensor; default grey.

    Returns:
        ``(points (M, 3) float32, colors (M, 3) uint8)`` in row-major pixel order, ``M`` = valid pixels.
    """
    from fmgeo import unproject_depth

    arr = depth.detach().cpu().numpy() if hasattr(depth, "detach") else np.asarray(depth)
    d = torch.as_tensor(squeeze_leading(arr), dtype=torch.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {tuple(np.shape(depth))}")
    H, W = d.shape
    valid = torch.isfinite(d) & (d > 0)
    d = torch.where(valid, d, torch.zeros_like(d))
    Kt = torch.as_tensor(K.detach().cpu().numpy() if hasattr(K, "detach") else np.asarray(K), dtype=torch.float64)
    if Kt.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got shape {tuple(Kt.shape)}")
    X = unproject_depth(d[None, None], Kt[None])[0]  # (3, H, W)
    points = X.permute(1, 2, 0)[valid].numpy().astype(np.float32)
    if image is None:
        colors = np.full((points.shape[0], 3), 200, np.uint8)
    else:
        img = image.detach().cpu().movedim(0, -1).numpy() if hasattr(image, "detach") else np.asarray(image)
        if img.shape != (H, W, 3):
            raise ValueError(f"image must be (H, W, 3) = ({H}, {W}, 3) like depth, got shape {img.shape}")
        if img.dtype != np.uint8:
            img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        colors = img[valid.numpy()]
    return points, colors


def write_ply(path: str | Path, points, colors=None) -> Path:
    """Write a binary little-endian PLY with ``float x, y, z`` and ``uchar red, green, blue`` per vertex.

    Args:
        path: output file.
        points: ``(M, 3)`` positions.
        colors: ``(M, 3)`` uint8 RGB; default grey.
    """
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (M, 3), got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("points hold non-finite values")
    cols = np.full(pts.shape, 200, np.uint8) if colors is None else np.asarray(colors)
    if cols.shape != pts.shape:
        raise ValueError(f"colors must be (M, 3) = {pts.shape} like points, got shape {cols.shape}")
    vertex = np.empty(pts.shape[0], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                           ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    cols = cols.astype(np.uint8)
    vertex["red"], vertex["green"], vertex["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by fmd (source camera frame)\n"
              f"element vertex {pts.shape[0]}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
    return path


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY written by :func:`write_ply`.

    Returns:
        ``(points (M, 3) float32, colors (M, 3) uint8)``.

    Raises:
        FileNotFoundError: missing file.
        ValueError: not a binary little-endian PLY with exactly this vertex layout, or truncated.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PLY file {str(path)!r} does not exist")
    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{str(path)!r} is not a PLY file")
    header = raw[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{str(path)!r}: only binary little-endian PLY is read")
    props = [line.split()[-1] for line in header if line.startswith("property")]
    if props != ["x", "y", "z", "red", "green", "blue"]:
        raise ValueError(f"{str(path)!r}: vertex properties {props}, expected x y z red green blue")
    count = next((int(line.split()[2]) for line in header if line.startswith("element vertex")), None)
    if count is None:
        raise ValueError(f"{str(path)!r}: no 'element vertex' line")
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    body = raw[end + len(b"end_header\n"):]
    if len(body) != count * dtype.itemsize:
        raise ValueError(f"{str(path)!r}: {len(body)} data bytes for {count} vertices of {dtype.itemsize} bytes")
    v = np.frombuffer(body, dtype=dtype)
    points = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    colors = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8)
    return points, colors
