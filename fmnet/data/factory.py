"""``make_dataset``: one entry point for every dataset format."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple, Union

from torch.utils.data import Dataset

__all__ = ["DATASET_FORMATS", "make_dataset"]

DATASET_FORMATS = ("gta", "demon", "tum", "7scenes", "scannet", "kitti", "colmap", "nerf", "synthetic", "teacher")


def make_dataset(format: str, path: Optional[Union[str, Path]] = None, num_views: int = 2,
                 size: Tuple[int, int] = (320, 256), **kw) -> Dataset:
    """Build a dataset that yields samples of the sample contract.

    Args:
        format: one of ``gta``, ``demon``, ``tum``, ``7scenes``, ``scannet``, ``kitti`` (odometry), ``colmap``,
            ``nerf`` (NeRF / instant-ngp ``transforms.json``), ``synthetic``, ``teacher`` (real sequences labelled
            by the classic pipeline, ``fmnet.data.teacher``).
        path: dataset root (file or folder; unused for ``synthetic``).
        num_views: views per sample, the source included: ``N = num_views - 1`` targets (2 = one pair).
        size: network input size ``(W, H)``; images are resized/cropped to it with K adjusted.
        **kw: format-specific options, passed to the dataset class.

    Returns:
        The dataset.
    """
    if format not in DATASET_FORMATS:
        raise ValueError(f"format must be one of {DATASET_FORMATS}, got {format!r}")
    if format == "synthetic":
        from fmnet.data.synthetic import SyntheticDataset

        return SyntheticDataset(num_views=num_views, size=size, **kw)
    if path is None:
        raise ValueError(f"path is required for format {format!r}")
    if format == "teacher":
        from fmnet.data.teacher import TeacherDataset

        return TeacherDataset(path, num_views=num_views, size=size, **kw)
    if format == "gta":
        from fmnet.data.gta import GTASfMDataset as cls
    elif format == "demon":
        from fmnet.data.demon import DeMoNDataset as cls
    elif format == "tum":
        from fmnet.data.tum import TUMDataset as cls
    elif format == "7scenes":
        from fmnet.data.sevenscenes import SevenScenesDataset as cls
    elif format == "scannet":
        from fmnet.data.scannet import ScanNetDataset as cls
    elif format == "kitti":
        from fmnet.data.kitti import KITTIOdometryDataset as cls
    elif format == "nerf":
        from fmnet.data.nerf import NerfDataset as cls
    else:
        from fmnet.data.colmap import ColmapDataset as cls
    return cls(path, num_views=num_views, size=size, **kw)
