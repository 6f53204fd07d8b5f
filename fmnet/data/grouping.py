"""Grouping of the frames of a sequence into samples: one source and N targets, by frame gap or by baseline."""

from __future__ import annotations

import math
from typing import List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["groups_by_gap", "groups_by_baseline"]


def groups_by_gap(num_frames: int, num_views: int, gap: int = 1, stride: int = 1) -> List[Tuple[int, ...]]:
    """Source ``i`` with targets ``i + gap, i + 2 gap, ...``.

    Args:
        num_frames: frames in the sequence.
        num_views: views per group, the source included (``N = num_views - 1`` targets).
        gap: frame distance between consecutive views.
        stride: step between consecutive sources.

    Returns:
        List of index tuples ``(source, target_1, ..., target_N)``.
    """
    if num_views < 2:
        raise ValueError(f"num_views counts all views (source + targets) and must be >= 2, got {num_views}")
    if gap < 1 or stride < 1:
        raise ValueError(f"gap and stride must be >= 1, got gap={gap}, stride={stride}")
    span = gap * (num_views - 1)
    return [tuple(i + k * gap for k in range(num_views)) for i in range(0, num_frames - span, stride)]


def _rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def groups_by_baseline(cam2world: Sequence[Optional[np.ndarray]], num_views: int, min_baseline: float,
                       max_baseline: float, max_rotation_deg: float = 30.0, stride: int = 1,
                       max_search: int = 200) -> List[Tuple[int, ...]]:
    """Source ``i`` with the next frames whose distance to the source is in ``[min_baseline, max_baseline]``
    and whose viewing direction differs by at most ``max_rotation_deg`` (a proxy for enough overlap).

    Targets are taken in frame order, each at least ``min_baseline`` from the source and from the previous
    target. Frames without a pose (None) are skipped.

    Args:
        cam2world: per frame (4, 4) camera-to-world pose or None.
        num_views: views per group, the source included.
        min_baseline, max_baseline: allowed camera distance to the source (units of the poses).
        max_rotation_deg: allowed rotation angle to the source.
        stride: step between candidate sources.
        max_search: frames after the source that are searched.

    Returns:
        List of index tuples ``(source, target_1, ..., target_N)``.
    """
    if num_views < 2:
        raise ValueError(f"num_views counts all views (source + targets) and must be >= 2, got {num_views}")
    if not 0 <= min_baseline <= max_baseline:
        raise ValueError(f"need 0 <= min_baseline <= max_baseline, got {min_baseline}, {max_baseline}")
    groups = []
    n = len(cam2world)
    for i in range(0, n, stride):
        src = cam2world[i]
        if src is None:
            continue
        chosen = [i]
        for j in range(i + 1, min(n, i + 1 + max_search)):
            pj = cam2world[j]
            if pj is None:
                continue
            d = float(np.linalg.norm(pj[:3, 3] - src[:3, 3]))
            if not min_baseline <= d <= max_baseline:
                continue
            if _rotation_deg(src[:3, :3], pj[:3, :3]) > max_rotation_deg:
                continue
            prev = cam2world[chosen[-1]]
            if len(chosen) > 1 and float(np.linalg.norm(pj[:3, 3] - prev[:3, 3])) < min_baseline:
                continue
            chosen.append(j)
            if len(chosen) == num_views:
                groups.append(tuple(chosen))
                break
    return groups
