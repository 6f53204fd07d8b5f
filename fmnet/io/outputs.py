"""Everything ``fmd infer`` writes for one source image, in one folder.

Layout of ``write_prediction(folder, ...)`` (``<t>`` = a target's index and file stem, e.g. ``1_frame0002``)::

    source.png            the source as the network saw it (resized); every map below has its size
    target_<t>.png        the targets as the network saw them (when given)
    intrinsics.txt        K of those pixels (3x3, pixel centres at integer coordinates)
    depth.npy             (H, W) float32 z-depth, 0 = invalid
    depth.pfm             the same as PFM
    depth_div<D>.png      16-bit PNG, depth = value / D (D also in the PNG text chunk 'depth_divisor')
    depth_color.png       inverse depth, colour-coded (near = bright)
    flow_<t>.flo          source -> target flow (Middlebury .flo), pixels of source.png
    flow_<t>.png          the flow, colour wheel
    poses.txt             T_tgt_src per target, 4x4 text
    poses_tum.txt         camera-to-world of every view (world = source camera), TUM lines
    colmap/               COLMAP text model (cameras, images, rigs, frames) of the views
    points.ply            coloured binary PLY of the valid depth pixels (source camera frame)
    summary.png           source | flows | inverse depth [| ground truth]
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fmnet.io.depth import depth_png16_divisor, squeeze_leading, write_depth_npy, write_depth_png16, write_pfm
from fmnet.io.flow import write_flo, write_flow_png
from fmnet.io.images import image_from_tensor, write_image
from fmnet.io.pointcloud import points_from_depth, write_ply
from fmnet.io.poses import write_colmap_model, write_poses_txt, write_tum
from fmnet.io.visualize import color_from_inverse_depth, write_summary

__all__ = ["write_prediction", "target_tag"]


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def target_tag(index: int, name: str) -> str:
    """File-name tag of target ``index`` (1-based): ``"<index>_<stem>"`` with unsafe characters replaced."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).stem) or "target"
    return f"{index}_{stem}"


def write_prediction(folder: str | Path, source, K, depth, flows, T_tgt_src, *, targets=None,
                     source_name: str = "source.png", target_names: Sequence[str] | None = None,
                     unit: str = "unit-length translation", depth_gt=None) -> dict[str, Path | list[Path]]:
    """Write the depth, flows, poses, point cloud and pictures of one source.

    Args:
        folder: output folder (created).
        source: ``(3, H, W)`` tensor in ``[0, 1]`` (or ``(H, W, 3)`` uint8 array): the network's input.
        K: ``(3, 3)`` intrinsics of ``source``'s pixels.
        depth: ``(H, W)`` or ``(1, H, W)`` depth.
        flows: ``(N, 2, H, W)`` source -> target flows.
        T_tgt_src: ``(N, 4, 4)`` poses.
        targets: optional ``(N, 3, H, W)`` target images, saved beside the source.
        source_name: the source image's file name (COLMAP and TUM files name the views).
        target_names: the ``N`` target file names.
        unit: what a depth / translation of 1 means (``"metre"`` with a known baseline).
        depth_gt: optional ``(H, W)`` ground truth shown in the summary.

    Returns:
        Dict from the kinds above (``"depth_npy"``, ``"depth_pfm"``, ``"depth_png16"``, ``"depth_color"``,
        ``"flo"`` and ``"flow_png"`` (lists), ``"poses"``, ``"tum"``, ``"colmap"``, ``"ply"``, ``"summary"``,
        ``"source"``, ``"targets"``, ``"intrinsics"``) to paths.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    src = image_from_tensor(source) if hasattr(source, "detach") else np.asarray(source)
    H, W = src.shape[:2]
    d = squeeze_leading(_np(depth)).astype(np.float32)
    if d.shape != (H, W):
        raise ValueError(f"depth is {d.shape[-1]}x{d.shape[0]} but source is {W}x{H}")
    fl = _np(flows).astype(np.float32)
    T = _np(T_tgt_src).astype(np.float64)
    Kn = _np(K).astype(np.float64)
    if fl.ndim != 4 or fl.shape[1:] != (2, H, W):
        raise ValueError(f"flows must be (N, 2, {H}, {W}), got shape {fl.shape}")
    if T.shape != (fl.shape[0], 4, 4):
        raise ValueError(f"T_tgt_src must be ({fl.shape[0]}, 4, 4) like flows, got shape {T.shape}")
    names = list(target_names) if target_names is not None else [f"target{i + 1}.png" for i in range(fl.shape[0])]
    if len(names) != fl.shape[0]:
        raise ValueError(f"target_names has {len(names)} entries for {fl.shape[0]} flows")
    tags = [target_tag(i + 1, n) for i, n in enumerate(names)]

    out: dict[str, Path | list[Path]] = {}
    out["source"] = write_image(folder / "source.png", src)
    if targets is not None:
        out["targets"] = [write_image(folder / f"target_{tag}.png", image_from_tensor(img))
                          for tag, img in zip(tags, targets)]
    np.savetxt(folder / "intrinsics.txt", Kn, fmt="%.9g",
               header=f"K (3x3) of the {W}x{H} images in this folder; pixel centres at integer coordinates")
    out["intrinsics"] = folder / "intrinsics.txt"
    out["depth_npy"] = write_depth_npy(folder / "depth.npy", d)
    out["depth_pfm"] = write_pfm(folder / "depth.pfm", np.where(np.isfinite(d) & (d > 0), d, 0.0))
    divisor = depth_png16_divisor(d)
    out["depth_png16"], _ = write_depth_png16(folder / f"depth_div{divisor}.png", d, divisor, unit=unit)
    out["depth_color"] = write_image(folder / "depth_color.png", color_from_inverse_depth(d))
    out["flo"] = [write_flo(folder / f"flow_{tag}.flo", f) for tag, f in zip(tags, fl)]
    max_mag = float(np.hypot(fl[:, 0], fl[:, 1]).max()) if fl.size else 1.0
    out["flow_png"] = [write_flow_png(folder / f"flow_{tag}.png", f, max_mag) for tag, f in zip(tags, fl)]
    out["poses"] = write_poses_txt(folder / "poses.txt", T, names, source_name, unit)
    out["tum"] = write_tum(folder / "poses_tum.txt", T, names, source_name)
    out["colmap"] = write_colmap_model(folder / "colmap", Kn, (W, H), T, names, source_name)
    points, colors = points_from_depth(d, Kn, src)
    out["ply"] = write_ply(folder / "points.ply", points, colors)
    out["summary"] = write_summary(folder / "summary.png", src, list(fl), d, depth_gt, names)
    return out
