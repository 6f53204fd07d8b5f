"""Base dataset of the real-data loaders: sequences of posed frames grouped into samples (1 source + N targets).

A loader lists its frames as :class:`Frame` records (lazy readers, K, camera-to-world pose) per sequence and
passes them here; this class groups them, reads and checks the files, resizes/crops to the network size with K
adjusted, and builds the sample dict (relative poses, source depth, and GT flow when every view has depth).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import torch
from torch.utils.data import Dataset

from fmnet.data.grouping import groups_by_baseline, groups_by_gap
from fmnet.data.readers import check_pose_matrix
from fmnet.data.sample import sample_from_views
from fmnet.data.transforms import resize_crop

__all__ = ["Frame", "PosedFramesDataset"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Frame:
    """One view of a sequence.

    Attributes:
        name: identifier (file stem or key).
        image: callable returning RGB float32 (H, W, 3) in [0, 1] (picklable, e.g. ``functools.partial``).
        K: (3, 3) intrinsics of the image's pixels.
        cam2world: (4, 4) camera-to-world pose, or None when unknown.
        depth: optional callable returning (H, W) float32 z-depth in metres (0 = invalid) of the image's pixels.
    """

    name: str
    image: Callable[[], np.ndarray]
    K: np.ndarray
    cam2world: Optional[np.ndarray] = None
    depth: Optional[Callable[[], np.ndarray]] = None


class PosedFramesDataset(Dataset):
    """Samples of grouped posed frames.

    Args:
        sequences: mapping sequence name -> frames in temporal order.
        num_views: views per sample, the source included (``N = num_views - 1`` targets).
        size: output ``(W, H)``; None keeps the native size.
        grouping: ``gap`` (source i, targets i + gap, i + 2 gap, ...), ``baseline`` (targets by camera distance,
            see :func:`groups_by_baseline`) or ``all`` (one sample per sequence, frames in order; for pair/tuple
            datasets).
        gap: frame gap for ``gap`` grouping.
        stride: step between sources.
        min_baseline, max_baseline, max_rotation_deg: limits for ``baseline`` grouping (pose units, degrees).
        mode: ``crop`` (uniform scale + centre crop) or ``resize``.
        with_flow: compute GT flow (and its occlusion test) when every view of a sample has depth.
        occlusion_tolerance: relative depth tolerance of the occlusion test.
        nonfinite_depth: ``"error"`` (default) raises on NaN/inf depth; ``"zero"`` treats it as invalid (0), for
            datasets that mark missing depth that way.
        transform: optional callable applied to each sample.
    """

    def __init__(self, sequences: Dict[str, List[Frame]], num_views: int = 2,
                 size: Optional[Tuple[int, int]] = (320, 256), grouping: str = "gap", gap: int = 1, stride: int = 1,
                 min_baseline: float = 0.05, max_baseline: float = 1.0, max_rotation_deg: float = 30.0,
                 mode: str = "crop", with_flow: bool = True, occlusion_tolerance: float = 0.01,
                 nonfinite_depth: str = "error",
                 transform: Optional[Callable[[Dict[str, object]], Dict[str, object]]] = None):
        if num_views < 2:
            raise ValueError(f"num_views counts all views (source + targets) and must be >= 2, got {num_views}")
        if grouping not in ("gap", "baseline", "all"):
            raise ValueError(f"grouping must be 'gap', 'baseline' or 'all', got {grouping!r}")
        if mode not in ("crop", "resize"):
            raise ValueError(f"mode must be 'crop' or 'resize', got {mode!r}")
        if nonfinite_depth not in ("error", "zero"):
            raise ValueError(f"nonfinite_depth must be 'error' or 'zero', got {nonfinite_depth!r}")
        self.nonfinite_depth = nonfinite_depth
        self.sequences = sequences
        self.num_views = int(num_views)
        self.size = None if size is None else (int(size[0]), int(size[1]))
        self.mode = mode
        self.with_flow = with_flow
        self.occlusion_tolerance = occlusion_tolerance
        self.transform = transform
        self.groups: List[Tuple[str, Tuple[int, ...]]] = []
        for seq, frames in sequences.items():
            if grouping == "all":
                if len(frames) >= self.num_views:
                    self.groups.append((seq, tuple(range(self.num_views))))
                continue
            if grouping == "gap":
                idx = groups_by_gap(len(frames), self.num_views, gap, stride)
            else:
                idx = groups_by_baseline([f.cam2world for f in frames], self.num_views, min_baseline, max_baseline,
                                         max_rotation_deg, stride)
            self.groups.extend((seq, g) for g in idx)
        if not self.groups:
            n = sum(len(f) for f in sequences.values())
            raise ValueError(f"no samples of {self.num_views} views could be formed from {len(sequences)} "
                             f"sequence(s) with {n} frame(s) (grouping={grouping!r}, gap={gap}); lower num_views "
                             f"or the gap / baseline limits")

    def __len__(self) -> int:
        return len(self.groups)

    def _load_view(self, frame: Frame, with_depth: bool):
        image = frame.image()
        depth = frame.depth() if (with_depth and frame.depth is not None) else None
        if depth is not None:
            if depth.shape != image.shape[:2]:
                raise ValueError(f"{frame.name}: depth size {depth.shape[1]}x{depth.shape[0]} differs from the "
                                 f"image size {image.shape[1]}x{image.shape[0]}")
            bad = ~np.isfinite(depth)
            if bad.any():
                if self.nonfinite_depth == "error":
                    raise ValueError(f"{frame.name}: depth has {int(bad.sum())} non-finite values (pass "
                                     f"nonfinite_depth='zero' if the dataset marks missing depth that way)")
                depth = np.where(bad, 0.0, depth).astype(np.float32)
            if (depth < 0).any():
                raise ValueError(f"{frame.name}: depth has negative values (min {float(depth.min()):.3g})")
        size = self.size or (image.shape[1], image.shape[0])
        return resize_crop(image, frame.K, size, depth, self.mode)

    def __getitem__(self, index: int) -> Dict[str, object]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for a dataset of {len(self)} samples")
        seq, idx = self.groups[index]
        frames = [self.sequences[seq][i] for i in idx]
        with_depth = [f.depth is not None for f in frames]
        views = [self._load_view(f, True) for f in frames]
        K = views[0][1]
        for f, (_, Kv, _) in zip(frames[1:], views[1:]):
            if np.abs(Kv - K).max() > 1e-3 * max(1.0, float(np.abs(K).max())):
                raise ValueError(f"{f.name}: intrinsics differ from the source's; fmnet samples share one K "
                                 f"(source K {K.tolist()}, this view {Kv.tolist()})")
        poses = None
        if all(f.cam2world is not None for f in frames):
            poses = torch.tensor(np.stack([check_pose_matrix(f.cam2world, f.name) for f in frames]))
        images = torch.from_numpy(np.stack([v[0] for v in views])).permute(0, 3, 1, 2).contiguous()
        depths = None
        if with_depth[0]:
            depths = torch.stack([torch.from_numpy(v[2]) if v[2] is not None else
                                  torch.zeros(images.shape[-2:]) for v in views])[:, None]
        sample = sample_from_views(images, torch.tensor(K), poses, f"{seq}/{frames[0].name}", depths=depths,
                                   with_flow=self.with_flow and all(with_depth),
                                   occlusion_tolerance=self.occlusion_tolerance)
        return self.transform(sample) if self.transform is not None else sample
