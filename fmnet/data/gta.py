"""GTA-SfM layout: one .hdf5 per sequence (the original dataset and ``fmd generate`` write the same keys).

Per frame ``i`` (0, 1, ...): ``image_i`` encoded image bytes as a uint8 array (``cv2.imdecode`` -> BGR),
``K_i`` (3, 3) intrinsics in pixels, ``pose_i`` (4, 4) camera-to-world, ``depth_i`` (H, W) float z-depth
(0 = invalid; the generator writes 0 for sky).
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Dict, List, Optional, Union

import cv2
import h5py
import numpy as np
import torch

from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.readers import decode_rgb

__all__ = ["write_gta_file", "read_gta_frame_count", "GTASfMDataset"]

logger = logging.getLogger(__name__)


def write_gta_file(path: Union[str, Path], images: torch.Tensor, K: torch.Tensor, cam2world: torch.Tensor,
                   depths: torch.Tensor, attrs: Optional[Dict[str, object]] = None) -> None:
    """Write one sequence in the GTA-SfM layout.

    Args:
        path: output .hdf5 file (overwritten).
        images: (V, 3, H, W) RGB in [0, 1] (stored as 8-bit PNG).
        K: (3, 3) intrinsics shared by the views, or (V, 3, 3).
        cam2world: (V, 4, 4) camera-to-world poses.
        depths: (V, 1, H, W) z-depth, 0 = invalid.
        attrs: optional file attributes (e.g. the generator seed and scene kind).
    """
    v = images.shape[0]
    if cam2world.shape != (v, 4, 4) or depths.shape[0] != v or depths.shape[-2:] != images.shape[-2:]:
        raise ValueError(f"images {tuple(images.shape)}, cam2world {tuple(cam2world.shape)} and depths "
                         f"{tuple(depths.shape)} must describe the same V views of the same size")
    Ks = K[None].expand(v, 3, 3) if K.dim() == 2 else K
    with h5py.File(str(path), "w") as f:
        for i in range(v):
            rgb = (images[i].permute(1, 2, 0).clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
            ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if not ok:
                raise RuntimeError(f"PNG encoding of frame {i} failed")
            f.create_dataset(f"image_{i}", data=np.frombuffer(png.tobytes(), np.uint8))
            f.create_dataset(f"K_{i}", data=Ks[i].double().numpy())
            f.create_dataset(f"pose_{i}", data=cam2world[i].double().numpy())
            f.create_dataset(f"depth_{i}", data=depths[i, 0].float().numpy(), compression="gzip",
                             compression_opts=1)
        for k, val in (attrs or {}).items():
            f.attrs[k] = val


def read_gta_frame_count(path: Union[str, Path]) -> int:
    """Number of consecutive frames ``0..n-1`` with all four keys in a GTA-SfM file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"GTA-SfM file not found: {p}")
    try:
        with h5py.File(str(p), "r") as f:
            n = 0
            while all(f"{k}_{n}" in f for k in ("image", "K", "pose", "depth")):
                n += 1
            if n == 0:
                raise ValueError(f"{p}: no GTA-SfM frames (keys image_0, K_0, pose_0, depth_0) found; keys: "
                                 f"{sorted(f.keys())[:8]}")
    except OSError as exc:
        raise ValueError(f"{p} cannot be read as HDF5 ({exc})") from None
    return n


def _read(path: str, key: str) -> np.ndarray:
    with h5py.File(path, "r") as f:
        return f[key][()]


def _image(path: str, i: int) -> np.ndarray:
    return decode_rgb(_read(path, f"image_{i}"), f"{path}:image_{i}")


def _depth(path: str, i: int) -> np.ndarray:
    return np.asarray(_read(path, f"depth_{i}"), dtype=np.float32)


class GTASfMDataset(PosedFramesDataset):
    """GTA-SfM sequences (``.hdf5`` files): ours from ``fmd generate`` or the original dataset.

    Args:
        path: one .hdf5 file or a folder searched recursively for ``*.hdf5`` / ``*.h5``.
        num_views: views per sample, the source included. For generated files (one source + targets, all
            looking at the same scene) the default grouping is one sample per file (``grouping="all"``).
        size: output ``(W, H)``.
        **kw: grouping and other options of :class:`PosedFramesDataset` (e.g. ``grouping="gap", gap=2``).
    """

    def __init__(self, path: Union[str, Path], num_views: int = 2, size=(320, 256), grouping: str = "all", **kw):
        root = Path(path)
        if root.is_dir():
            files = sorted(list(root.rglob("*.hdf5")) + list(root.rglob("*.h5")))
            if not files:
                raise FileNotFoundError(f"no .hdf5 files under {root}")
        elif root.is_file():
            files = [root]
        else:
            raise FileNotFoundError(f"GTA-SfM path not found: {root}")
        sequences: Dict[str, List[Frame]] = {}
        for fp in files:
            n = read_gta_frame_count(fp)
            with h5py.File(str(fp), "r") as f:
                Ks = [np.asarray(f[f"K_{i}"][()], np.float64) for i in range(n)]
                poses = [np.asarray(f[f"pose_{i}"][()], np.float64) for i in range(n)]
            for i, K in enumerate(Ks):
                if K.shape != (3, 3) or poses[i].shape != (4, 4):
                    raise ValueError(f"{fp}: K_{i} must be 3x3 and pose_{i} 4x4, got {K.shape}, {poses[i].shape}")
            key = str(fp.relative_to(root)) if root.is_dir() else fp.name
            sequences[key] = [Frame(name=f"{i}", image=functools.partial(_image, str(fp), i), K=Ks[i],
                                    cam2world=poses[i], depth=functools.partial(_depth, str(fp), i))
                              for i in range(n)]
        super().__init__(sequences, num_views=num_views, size=size, grouping=grouping, **kw)
