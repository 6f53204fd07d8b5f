"""Pictures of the results: inverse-depth colour maps and a one-row summary like the paper's figures.

The summary puts side by side: the source image, the flow to every target (Middlebury colour wheel, one shared
scale), the predicted inverse depth and, when given, the ground-truth inverse depth on the same colour scale.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from fmnet.io.depth import squeeze_leading
from fmnet.io.flow import _as_flow, color_from_flow
from fmnet.io.images import write_image

__all__ = ["inverse_depth_range", "color_from_scalar", "color_from_inverse_depth", "summary_image", "write_summary"]


def _as_map(depth) -> np.ndarray:
    arr = depth.detach().cpu().numpy() if hasattr(depth, "detach") else np.asarray(depth)
    arr = squeeze_leading(arr).astype(np.float64)
    if arr.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {np.shape(depth)}")
    return arr


def inverse_depth_range(depth, low: float = 2.0, high: float = 98.0) -> tuple[float, float]:
    """Robust ``(min, max)`` of ``1 / depth`` over valid pixels: the ``low`` and ``high`` percentiles."""
    d = _as_map(depth)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return 0.0, 1.0
    inv = 1.0 / d[valid]
    lo, hi = np.percentile(inv, [low, high])
    return float(lo), float(hi if hi > lo else lo + 1e-6)


def color_from_scalar(values, valid=None, value_range: tuple[float, float] | None = None,
                      colormap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
    """Colour-code a scalar map (an inverse depth, an error): ``(H, W)`` -> ``(H, W, 3)`` uint8 RGB, invalid black.

    Args:
        values: ``(H, W)`` array or tensor.
        valid: ``(H, W)`` bool (default: the finite values); non-finite values are always invalid.
        value_range: values mapped to the ends of the colour map; default the 2nd and 98th percentiles of the
            valid values.
        colormap: an OpenCV colour map id (e.g. ``cv2.COLORMAP_HOT`` for errors).
    """
    v = values.detach().float().cpu().numpy() if hasattr(values, "detach") else np.asarray(values, np.float64)
    v = squeeze_leading(np.asarray(v, np.float64))
    if v.ndim != 2:
        raise ValueError(f"values must be (H, W), got shape {np.shape(values)}")
    ok = np.isfinite(v)
    if valid is not None:
        ok &= squeeze_leading(np.asarray(valid.detach().cpu().numpy() if hasattr(valid, "detach") else valid)
                              ).astype(bool)
    if value_range is None:
        lo, hi = (np.percentile(v[ok], [2, 98]) if ok.any() else (0.0, 1.0))
    else:
        lo, hi = value_range
    x = np.clip((np.where(ok, v, lo) - lo) / max(float(hi) - float(lo), 1e-12), 0.0, 1.0)
    bgr = cv2.applyColorMap((x * 255.0 + 0.5).astype(np.uint8), colormap)
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    rgb[~ok] = 0
    return rgb


def color_from_inverse_depth(depth, value_range: tuple[float, float] | None = None,
                             colormap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
    """Colour-code ``1 / depth`` (near = bright): ``(H, W)`` depth -> ``(H, W, 3)`` uint8 RGB, invalid black.

    Args:
        depth: ``(H, W)`` z-depth, 0 or non-finite = invalid.
        value_range: inverse depths mapped to the ends of the colour map; default :func:`inverse_depth_range`.
        colormap: an OpenCV colour map id.
    """
    d = _as_map(depth)
    valid = np.isfinite(d) & (d > 0)
    lo, hi = inverse_depth_range(d) if value_range is None else value_range
    inv = np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0)
    return color_from_scalar(inv, valid, (lo, hi), colormap)


def _to_uint8(img) -> np.ndarray:
    arr = img.detach().cpu().movedim(0, -1).numpy() if hasattr(img, "detach") else np.asarray(img)
    if arr.dtype != np.uint8:
        arr = (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return arr


def _labelled(panel: np.ndarray, label: str, band: int) -> np.ndarray:
    out = np.full((panel.shape[0] + band, panel.shape[1], 3), 255, np.uint8)
    out[band:] = panel
    scale = band / 40.0
    cv2.putText(out, label[:40], (4, int(band * 0.72)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0),
                max(1, int(round(scale * 2))), cv2.LINE_AA)
    return out


def summary_image(source, flows: Sequence, depth, depth_gt=None, target_names: Sequence[str] | None = None
                  ) -> np.ndarray:
    """One labelled row: source | flow to each target | inverse depth [| ground-truth inverse depth].

    Args:
        source: ``(H, W, 3)`` RGB (uint8 or float ``[0, 1]``) or ``(3, H, W)`` tensor.
        flows: ``N`` flows, each ``(H, W, 2)`` or ``(2, H, W)``, shown with one shared magnitude scale.
        depth: ``(H, W)`` predicted depth.
        depth_gt: optional ``(H, W)`` ground truth, shown on the prediction's colour scale after scaling the
            prediction by the median ratio (depth from a unit translation has an arbitrary scale).
        target_names: labels of the flow panels.

    Returns:
        ``(H + band, W * (N + 2 [+1]), 3)`` uint8 RGB.
    """
    src = _to_uint8(source)
    H, W = src.shape[:2]
    flow_arrs = [_as_flow(f, f"flows[{i}]") for i, f in enumerate(flows)]
    for i, f in enumerate(flow_arrs):
        if f.shape[:2] != (H, W):
            raise ValueError(f"flows[{i}] is {f.shape[1]}x{f.shape[0]}, source is {W}x{H}")
    mags = [np.hypot(f[..., 0], f[..., 1]) for f in flow_arrs]
    max_mag = max((float(np.nanmax(np.where(np.isfinite(m), m, 0.0))) for m in mags), default=1.0)
    d = _as_map(depth)
    band = max(16, H // 12)
    panels = [_labelled(src, "source", band)]
    names = list(target_names) if target_names is not None else [f"target {i + 1}" for i in range(len(flows))]
    for name, f in zip(names, flow_arrs):
        panels.append(_labelled(color_from_flow(f, max_mag), f"flow -> {name}", band))
    if depth_gt is not None:
        g = _as_map(depth_gt)
        both = np.isfinite(d) & (d > 0) & np.isfinite(g) & (g > 0)
        ratio = float(np.median(g[both] / d[both])) if both.any() else 1.0
        rng = inverse_depth_range(g)
        panels.append(_labelled(color_from_inverse_depth(d * ratio, rng), "inverse depth (fmd)", band))
        panels.append(_labelled(color_from_inverse_depth(g, rng), "inverse depth (ground truth)", band))
    else:
        panels.append(_labelled(color_from_inverse_depth(d), "inverse depth", band))
    return np.concatenate(panels, axis=1)


def write_summary(path: str | Path, source, flows: Sequence, depth, depth_gt=None,
                  target_names: Sequence[str] | None = None) -> Path:
    """Write :func:`summary_image` as a PNG."""
    return write_image(path, summary_image(source, flows, depth, depth_gt, target_names))
