"""DeMoN's h5 test/train files (MVS, SUN3D, RGB-D, Scenes11 splits).

Layout: groups ``<seq>/frames/t0/v<N>/`` with datasets ``image`` (WebP bytes), ``depth`` (LZ4 block-compressed
float16, attributes ``extents = [H, W]`` and ``depth_metric`` = ``camera_z`` or ``ray_length``) and ``camera``
(17 float64: ``fx, fy, skew, cx, cy`` normalised by the image width/height, ``R`` column-major (9), ``t`` (3);
``X_cam = R X_world + t``). DeMoN's normalised principal point uses continuous coordinates (``cx = 0.5`` is the
image centre), converted here to pixel-centre coordinates: ``cx_px = cx W - 0.5``. Ray-length depth is converted
to z-depth. ``v0`` is the source, ``v1 ...`` the targets.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Dict, List, Tuple, Union

import h5py
import numpy as np

from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.readers import decode_rgb

__all__ = ["DeMoNDataset", "read_lz4half_depth", "write_demon_view", "camera_from_demon"]


def read_lz4half_depth(data: np.ndarray, extents: Tuple[int, int], what: str = "depth") -> np.ndarray:
    """Decode DeMoN's LZ4-compressed float16 depth to float32 (H, W); NaN/inf (DeMoN's invalid) -> 0."""
    import lz4.block

    h, w = int(extents[0]), int(extents[1])
    try:
        raw = lz4.block.decompress(np.asarray(data).tobytes(), uncompressed_size=2 * h * w)
    except Exception as exc:  # lz4.block.LZ4BlockError
        raise ValueError(f"{what}: LZ4 decompression failed ({exc})") from None
    if len(raw) != 2 * h * w:
        raise ValueError(f"{what}: decompressed {len(raw)} bytes, expected {2 * h * w} for {h}x{w} float16")
    d = np.frombuffer(raw, np.float16).astype(np.float32).reshape(h, w)
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def camera_from_demon(cam: np.ndarray, width: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
    """(K in pixels of a ``width x height`` image, 4x4 camera-to-world) from DeMoN's 17-value camera."""
    cam = np.asarray(cam, np.float64).reshape(-1)
    if cam.shape != (17,) or not np.isfinite(cam).all():
        raise ValueError(f"DeMoN camera must be 17 finite values, got shape {cam.shape}")
    fx, fy, skew, cx, cy = cam[:5]
    K = np.array([[fx * width, skew * width, cx * width - 0.5], [0.0, fy * height, cy * height - 0.5], [0, 0, 1]])
    R = cam[5:14].reshape(3, 3, order="F")
    t = cam[14:17]
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R, t
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t
    return K, c2w


def write_demon_view(group: h5py.Group, image_rgb: np.ndarray, depth: np.ndarray, K: np.ndarray,
                     cam2world: np.ndarray, depth_metric: str = "camera_z") -> None:
    """Write one view in DeMoN's layout (WebP image, LZ4 float16 depth, 17-value camera); K in pixels."""
    import cv2
    import lz4.block

    h, w = depth.shape
    ok, webp = cv2.imencode(".webp", cv2.cvtColor((np.clip(image_rgb, 0, 1) * 255 + 0.5).astype(np.uint8),
                                                  cv2.COLOR_RGB2BGR), [cv2.IMWRITE_WEBP_QUALITY, 101])
    if not ok:
        raise RuntimeError("WebP encoding failed")
    group.create_dataset("image", data=np.frombuffer(webp.tobytes(), np.int8))
    comp = lz4.block.compress(depth.astype(np.float16).tobytes(), store_size=False)
    ds = group.create_dataset("depth", data=np.frombuffer(comp, np.int8))
    ds.attrs["extents"] = np.array([h, w], np.int32)
    ds.attrs["depth_metric"] = np.bytes_(depth_metric)
    w2c = np.linalg.inv(cam2world)
    R, t = w2c[:3, :3], w2c[:3, 3]
    cam = np.concatenate([[K[0, 0] / w, K[1, 1] / h, K[0, 1] / w, (K[0, 2] + 0.5) / w, (K[1, 2] + 0.5) / h],
                          R.reshape(-1, order="F"), t])
    group.create_dataset("camera", data=cam.astype(np.float64))


def _view_image(path: str, key: str) -> np.ndarray:
    with h5py.File(path, "r") as f:
        return decode_rgb(f[key + "/image"][()], f"{path}:{key}/image")


def _view_depth(path: str, key: str, K: np.ndarray) -> np.ndarray:
    with h5py.File(path, "r") as f:
        ds = f[key + "/depth"]
        d = read_lz4half_depth(ds[()], tuple(ds.attrs["extents"]), f"{path}:{key}/depth")
        metric = ds.attrs.get("depth_metric", b"camera_z")
    metric = metric.decode() if isinstance(metric, bytes) else str(metric)
    if metric == "ray_length":  # z = r / |K^-1 [u, v, 1]|
        h, w = d.shape
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        x = (u - K[0, 2]) / K[0, 0]
        y = (v - K[1, 2]) / K[1, 1]
        d = (d / np.sqrt(x * x + y * y + 1)).astype(np.float32)
    elif metric != "camera_z":
        raise ValueError(f"{path}:{key}/depth: unknown depth_metric {metric!r}")
    return d


class DeMoNDataset(PosedFramesDataset):
    """DeMoN h5 sequences: one sample per sequence, ``v0`` the source and ``v1, ...`` the targets.

    Args:
        path: one .h5 file or a folder of them.
        num_views: views per sample, the source included (the test sets have 2).
        size: output ``(W, H)``.
        **kw: other options of :class:`PosedFramesDataset`.
    """

    def __init__(self, path: Union[str, Path], num_views: int = 2, size=(320, 256), **kw):
        root = Path(path)
        files = sorted(root.glob("*.h5")) if root.is_dir() else [root]
        if not root.exists():
            raise FileNotFoundError(f"DeMoN path not found: {root}")
        if not files:
            raise FileNotFoundError(f"no .h5 files in {root}")
        sequences: Dict[str, List[Frame]] = {}
        for fp in files:
            try:
                f = h5py.File(str(fp), "r")
            except OSError as exc:
                raise ValueError(f"{fp} cannot be read as HDF5 ({exc})") from None
            with f:
                for seq in sorted(f.keys()):
                    base = f"{seq}/frames/t0"
                    if base not in f:
                        raise ValueError(f"{fp}: group {seq!r} lacks frames/t0 (not a DeMoN file?)")
                    views = sorted((k for k in f[base].keys() if k.startswith("v")), key=lambda k: int(k[1:]))
                    frames = []
                    for v in views:
                        key = f"{base}/{v}"
                        for part in ("image", "depth", "camera"):
                            if f"{key}/{part}" not in f:
                                raise ValueError(f"{fp}: {key} lacks {part!r}")
                        h, w = (int(x) for x in f[f"{key}/depth"].attrs["extents"])
                        K, c2w = camera_from_demon(f[f"{key}/camera"][()], w, h)
                        frames.append(Frame(v, functools.partial(_view_image, str(fp), key), K, c2w,
                                            functools.partial(_view_depth, str(fp), key, K)))
                    sequences[f"{fp.stem}/{seq}"] = frames
        kw.setdefault("grouping", "all")
        super().__init__(sequences, num_views=num_views, size=size, **kw)
