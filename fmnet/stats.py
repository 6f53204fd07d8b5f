"""Statistics behind the evaluation tables: bootstrap intervals over samples, depth completeness, hole filling.

Used by :mod:`fmnet.evaluate`; the protocol is written out in docs/cli.md (``fmd eval``).

- :func:`bootstrap_interval`: percentile bootstrap of the median and the mean of values that come in groups, one
  group per dataset sample (a sample's pose errors, one per target, stay together). Each of ``resamples`` draws
  takes as many groups as there are, with replacement, and recomputes the median and the mean of the values of the
  drawn groups; the interval is the central ``confidence`` share of these (2.5th and 97.5th percentiles for 95%).
  Figures from fewer than :data:`MIN_SAMPLES` samples get no interval: a bootstrap of two to four samples cannot
  leave their range and understates the scatter (two samples give [min, max] as a "95%" interval).
  The generator is ``numpy.random.default_rng(seed)``, so a figure's interval is reproducible, and two methods
  scored on the same number of samples are resampled with the same draws (paired resamples).
- :func:`depth_completeness`: the share of the ground-truth pixels (finite, > 0) at which a prediction gives a
  depth (finite, > 0).
- :func:`fill_nearest`: every pixel without a depth takes the depth of the nearest pixel with one (Euclidean
  distance in pixels; ties resolved by ``scipy.ndimage.distance_transform_edt``).
- :func:`intervals_overlap`: whether two closed intervals share a point.
- :func:`sign_test_p`, :func:`paired_log_ratio`: paired comparisons of two methods on the same samples: the sign
  test of on how many one is lower, and the geometric mean of the per-sample error ratios with a bootstrap interval
  and the Wilcoxon signed-rank test of their logarithms (which also weighs by how much, not only which way).

Example:
    >>> iv = bootstrap_interval([[1.0], [2.0], [3.0], [10.0]])
    >>> iv["median"], iv["mean"]  # [lo, hi] each
"""

from __future__ import annotations

import logging
import math
from typing import Sequence

import numpy as np
import torch

__all__ = ["RESAMPLES", "SEED", "CONFIDENCE", "MIN_SAMPLES", "bootstrap_interval", "sign_test_p", "paired_log_ratio",
           "depth_completeness", "fill_nearest", "intervals_overlap"]

log = logging.getLogger(__name__)

RESAMPLES = 1000
SEED = 0
CONFIDENCE = 0.95
MIN_SAMPLES = 5


def bootstrap_interval(groups: Sequence[Sequence[float]], resamples: int = RESAMPLES, seed: int = SEED,
                       confidence: float = CONFIDENCE, min_samples: int = MIN_SAMPLES) -> dict[str, list[float] | None]:
    """Percentile-bootstrap intervals of the median and the mean, resampling whole groups (samples).

    Args:
        groups: one sequence of values per sample; empty groups (a sample that gives no value to this figure) are
            left out before resampling. Non-finite values are dropped.
        resamples: number of bootstrap draws (0 turns the intervals off).
        seed: seed of ``numpy.random.default_rng``.
        confidence: central share of the bootstrap distribution, in (0, 1).
        min_samples: fewest non-empty groups that get an interval (at least 2).

    Returns:
        ``{"median": [lo, hi], "mean": [lo, hi]}``; both ``None`` with fewer than ``min_samples`` non-empty
        groups or ``resamples == 0``.

    Raises:
        ValueError: ``resamples`` < 0 or ``confidence`` outside (0, 1).
    """
    if resamples < 0:
        raise ValueError(f"resamples must be >= 0, got {resamples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    clean = [np.asarray([v for v in g if math.isfinite(v)], dtype=np.float64) for g in groups]
    clean = [g for g in clean if g.size]
    none: dict[str, list[float] | None] = {"median": None, "mean": None}
    if resamples == 0 or len(clean) < max(2, min_samples):
        return none
    n = len(clean)
    values = np.concatenate(clean)
    owner = np.concatenate([np.full(g.size, i) for i, g in enumerate(clean)])
    order = np.argsort(values, kind="stable")
    values, owner = values[order], owner[order]
    rng = np.random.default_rng(seed)
    counts = rng.multinomial(n, np.full(n, 1.0 / n), size=resamples)  # (B, n) draws of each sample
    weights = counts[:, owner]  # (B, m): how often each value is in each resample
    total = weights.sum(1)  # > 0: every group has a value
    cum = np.cumsum(weights, axis=1)
    lo_pos, hi_pos = (total - 1) // 2, total // 2  # the middle one or two of the sorted resample
    i_lo = (cum > lo_pos[:, None]).argmax(1)
    i_hi = (cum > hi_pos[:, None]).argmax(1)
    medians = 0.5 * (values[i_lo] + values[i_hi])
    means = (weights * values[None]).sum(1) / total
    q = [50.0 * (1.0 - confidence), 50.0 * (1.0 + confidence)]
    return {"median": [float(x) for x in np.percentile(medians, q)],
            "mean": [float(x) for x in np.percentile(means, q)]}


def _valid(x: torch.Tensor) -> torch.Tensor:
    return torch.isfinite(x) & (x > 0)


def depth_completeness(pred: torch.Tensor | None, gt: torch.Tensor) -> float:
    """Share of ground-truth pixels (finite, > 0) where ``pred`` has a depth (finite, > 0).

    Args:
        pred: ``(H, W)`` predicted depth (any shape equal to ``gt``'s), or ``None`` (no prediction: 0).
        gt: ground-truth depth.

    Returns:
        A share in [0, 1]; NaN when ``gt`` has no valid pixel.
    """
    g = _valid(gt)
    n = int(g.sum())
    if n == 0:
        return math.nan
    if pred is None:
        return 0.0
    if pred.shape != gt.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must have the same shape")
    return float((g & _valid(pred)).sum()) / n


def fill_nearest(depth: torch.Tensor) -> torch.Tensor | None:
    """Fills the holes of a depth map (pixels not finite or <= 0) with the depth of the nearest valid pixel.

    Args:
        depth: ``(H, W)`` depth.

    Returns:
        The filled ``(H, W)`` map (same dtype; valid pixels unchanged), or ``None`` when no pixel is valid.
    """
    from scipy import ndimage

    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {tuple(depth.shape)}")
    valid = _valid(depth)
    if bool(valid.all()):
        return depth
    if not bool(valid.any()):
        return None
    idx = ndimage.distance_transform_edt(~valid.cpu().numpy(), return_distances=False, return_indices=True)
    rows = torch.from_numpy(idx[0]).to(depth.device)
    cols = torch.from_numpy(idx[1]).to(depth.device)
    return depth[rows, cols]


def intervals_overlap(a: Sequence[float] | None, b: Sequence[float] | None) -> bool | None:
    """Whether closed intervals ``a = [lo, hi]`` and ``b`` share a point; ``None`` if either is missing."""
    if a is None or b is None:
        return None
    return bool(a[0] <= b[1] and b[0] <= a[1])


def sign_test_p(k: int, n: int) -> float:
    """Two-sided sign test: the probability of a split at least as uneven as ``k`` of ``n`` under p = 1/2 (paired
    comparisons: on how many of ``n`` pairs one method's error is the lower); 1 for ``n = 0``."""
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"sign_test_p: need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 1.0
    m = min(k, n - k)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(m + 1)) / 2 ** n)


def paired_log_ratio(a: Sequence[float], b: Sequence[float], resamples: int = RESAMPLES, seed: int = SEED,
                     confidence: float = CONFIDENCE, floor: float = 1e-6) -> dict[str, float | int | list[float] | None]:
    """How much lower B's errors are than A's on the same samples: the geometric mean of ``b / a``.

    Errors such as angles span orders of magnitude across pairs (0.3 deg on one, 40 on another), so a paired
    comparison on their logarithms weighs each pair alike; the sign test (:func:`sign_test_p`) uses only the
    direction of each difference, this also its size.

    Args:
        a: errors of method A, one per sample, shape ``(N,)``.
        b: errors of method B on the same samples, in the same order.
        resamples: bootstrap draws of the samples for the interval (0: none).
        seed: seed of ``numpy.random.default_rng``.
        confidence: central share of the bootstrap distribution, in (0, 1).
        floor: errors below it count as ``floor`` (an exact 0 has no logarithm).

    Returns:
        ``{"n", "ratio", "interval", "wilcoxon_p"}``: the number of pairs with both values finite, the geometric
        mean of ``b / a`` (< 1: B lower), its percentile-bootstrap interval (``None`` below :data:`MIN_SAMPLES`
        pairs or without resamples) and the two-sided Wilcoxon signed-rank p-value of ``log(b / a)`` (``None``
        below :data:`MIN_SAMPLES` pairs or when every pair is tied); ``ratio`` is ``None`` without pairs.

    Raises:
        ValueError: ``a`` and ``b`` of different lengths, ``resamples`` < 0, ``confidence`` outside (0, 1) or
            ``floor`` <= 0.
    """
    x, y = np.asarray(a, dtype=np.float64).ravel(), np.asarray(b, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"paired_log_ratio: a and b must pair up, got {x.size} and {y.size} values")
    if resamples < 0:
        raise ValueError(f"resamples must be >= 0, got {resamples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if not floor > 0:
        raise ValueError(f"floor must be > 0, got {floor}")
    keep = np.isfinite(x) & np.isfinite(y)
    d = np.log(np.maximum(y[keep], floor)) - np.log(np.maximum(x[keep], floor))
    out: dict[str, float | int | list[float] | None] = {"n": int(d.size), "ratio": None, "interval": None,
                                                         "wilcoxon_p": None}
    if not d.size:
        return out
    out["ratio"] = float(np.exp(d.mean()))
    if d.size >= MIN_SAMPLES and resamples > 0:
        rng = np.random.default_rng(seed)
        means = d[rng.integers(0, d.size, size=(resamples, d.size))].mean(1)
        q = [50.0 * (1.0 - confidence), 50.0 * (1.0 + confidence)]
        out["interval"] = [float(v) for v in np.exp(np.percentile(means, q))]
    if d.size >= MIN_SAMPLES and np.any(d != 0):
        from scipy.stats import wilcoxon

        out["wilcoxon_p"] = float(wilcoxon(d, zero_method="wilcox").pvalue)
    return out
