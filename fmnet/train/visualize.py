"""Training-time PNG panels: source image, flow (colour wheel), depth and error map side by side.

The colour maps are fmnet.io's (one of each): flow through the Middlebury wheel, inverse depth through magma,
errors through OpenCV's HOT map.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from fmnet.io.flow import color_from_flow
from fmnet.io.visualize import color_from_scalar

__all__ = ["colorize_flow", "colorize_scalar", "training_panel", "write_png"]

def colorize_scalar(values: torch.Tensor, valid: torch.Tensor | None = None, heat: bool = False,
                    vmax: float | None = None) -> np.ndarray:
    """A scalar map ``(H, W)`` -> RGB ``(H, W, 3)`` float in [0, 1]; invalid pixels black
    (:func:`fmnet.io.visualize.color_from_scalar`: magma for depth, OpenCV's ``HOT`` map for errors).

    Args:
        values: ``(H, W)`` map (e.g. inverse depth or an error).
        valid: ``(H, W)`` bool; default = finite values.
        heat: use the error ramp (black-red-yellow-white, from 0) instead of the depth ramp.
        vmax: value mapped to the top of the ramp (default: 98th percentile of the valid values).
    """
    v = values.detach().float().cpu().numpy()
    ok = np.isfinite(v) if valid is None else (valid.detach().cpu().numpy().astype(bool) & np.isfinite(v))
    lo = 0.0 if heat else (float(np.percentile(v[ok], 2)) if ok.any() else 0.0)
    hi = vmax if vmax is not None else (float(np.percentile(v[ok], 98)) if ok.any() else 1.0)
    rgb = color_from_scalar(v, ok, (lo, hi), cv2.COLORMAP_HOT if heat else cv2.COLORMAP_MAGMA)
    return rgb.astype(np.float32) / 255.0


def colorize_flow(flow: torch.Tensor, max_mag: float | None = None) -> np.ndarray:
    """Flow ``(2, H, W)`` -> RGB ``(H, W, 3)`` in [0, 1] with the Middlebury wheel of
    :func:`fmnet.io.flow.color_from_flow` (zero flow white); ``max_mag`` default: the 99th percentile."""
    f = flow.detach().float().cpu().numpy()
    mag = np.sqrt(np.nan_to_num(f[0]) ** 2 + np.nan_to_num(f[1]) ** 2)
    m = max_mag if max_mag is not None else max(float(np.percentile(mag, 99)), 1e-6)
    return color_from_flow(f, m).astype(np.float32) / 255.0


def training_panel(source: torch.Tensor, flow: torch.Tensor, depth: torch.Tensor | None,
                   depth_gt: torch.Tensor | None, flow_gt: torch.Tensor | None = None) -> np.ndarray:
    """Side-by-side panel ``[source | flow | depth | error]`` as an RGB uint8 array ``(H, 4W, 3)``.

    Args:
        source: ``(3, H, W)`` image in [0, 1].
        flow: ``(2, H, W)`` predicted flow (full-resolution pixels).
        depth: ``(H, W)`` predicted depth or None (flow stage): then the depth tile is black.
        depth_gt: ``(H, W)`` ground-truth depth (0 = invalid) or None.
        flow_gt: ``(2, H, W)`` ground-truth flow or None.

    Returns:
        uint8 RGB image. The error tile is ``|log d - log d_gt - mean|`` after optimal log-scale alignment when
        a depth is present, else the flow end-point error.
    """
    h, w = source.shape[-2:]
    img = source.detach().float().cpu().clamp(0, 1).permute(1, 2, 0).numpy()
    flow_rgb = colorize_flow(flow)
    black = np.zeros((h, w, 3), np.float32)
    depth_rgb, err_rgb = black, black
    if depth is not None:
        d = depth.detach().float().cpu()
        depth_rgb = colorize_scalar(1.0 / d.clamp_min(1e-6), valid=d > 0)
        if depth_gt is not None:
            gt = depth_gt.detach().float().cpu()
            ok = (gt > 0) & (d > 0) & torch.isfinite(d)
            if bool(ok.any()):
                z = torch.log(d.clamp_min(1e-6)) - torch.log(gt.clamp_min(1e-6))
                z = (z - z[ok].mean()).abs()
                err_rgb = colorize_scalar(z, valid=ok, heat=True, vmax=0.5)
    elif flow_gt is not None:
        epe = (flow.detach().float().cpu() - flow_gt.detach().float().cpu()).norm(dim=0)
        err_rgb = colorize_scalar(epe, heat=True, vmax=5.0)
    panel = np.concatenate([img, flow_rgb, depth_rgb, err_rgb], axis=1)
    return (np.clip(panel, 0, 1) * 255 + 0.5).astype(np.uint8)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Writes an RGB uint8 array as PNG (through OpenCV)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise ValueError(f"write_png: could not write {path}")
    return path
