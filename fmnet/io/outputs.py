"""Everything ``fmd infer`` writes for one source image, in one folder, written atomically.

Layout of ``write_prediction(folder, ...)`` (``<t>`` = a target's index and file stem, e.g. ``1_frame0002``)::

    source.png            the source image; every map below has its size
    target_<t>.png        the targets (when given), at the source's size
    intrinsics.txt        K of those pixels (3x3, pixel centres at integer coordinates)
    depth.npy             (H, W) float32 z-depth, 0 = invalid (no usable parallax, see FMDResult.valid)
    depth.pfm             the same as PFM
    depth_div<D>.png      16-bit PNG, depth = value / D (D also in the PNG text chunk 'depth_divisor')
    depth_color.png       inverse depth, colour-coded (near = bright, invalid = black)
    flow_<t>.flo          source -> target flow (Middlebury .flo), pixels of source.png
    flow_<t>.png          the flow, colour wheel
    poses.txt             T_tgt_src per target, 4x4 text
    poses_tum.txt         camera-to-world of every view (world = source camera), TUM lines
    colmap/               COLMAP text model: the camera of these images, the views' poses, coloured 3-D points
    points.ply            coloured binary PLY of the valid depth pixels (source camera frame)
    summary.png           source | flows | inverse depth [| ground truth]
    summary.json          written last: what the folder holds (a folder without it is not a complete result)

With ``atomic=True`` (the default) the files are written into a hidden temporary folder beside ``folder``, which
replaces ``folder`` (an earlier result) only once everything, ``summary.json`` last, is written: an interrupted or
failed write (a full disk, Ctrl-C) leaves the earlier result, or nothing, never a mixture.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from fmnet.io.depth import depth_png16_divisor, squeeze_leading, write_depth_npy, write_depth_png16, write_pfm
from fmnet.io.flow import write_flo, write_flow_png
from fmnet.io.images import image_from_tensor, write_image
from fmnet.interrupt import sigterm_as_interrupt
from fmnet.io.pointcloud import points_from_depth, write_ply
from fmnet.io.poses import consistent_observations, write_colmap_model, write_poses_txt, write_tum
from fmnet.io.visualize import color_from_inverse_depth, write_summary

__all__ = ["write_prediction", "upsample_prediction", "atomic_folder", "is_result_folder", "recover_interrupted",
           "target_tag", "safe_stem", "SUMMARY_NAME"]

log = logging.getLogger(__name__)

SUMMARY_NAME = "summary.json"
RESULT_FORMAT = "fmd-infer"
_RESULT_KEYS = ("format", "version", "complete", "source", "files")  # every summary.json fmd writes has these
_MAX_SUMMARY_BYTES = 16 * 2**20
_STALE = re.compile(r"^\.(?P<name>.+)\.(?P<kind>partial|old)-(?:(?P<pid>\d+)-)?[A-Za-z0-9_]+$")
COLMAP_MAX_ERROR = 2.0  # pixels: a COLMAP observation farther than this from its point's projection is left out
_NAME_MAX = 100  # characters of a stem kept in file and folder names (file systems allow 255 bytes in all)


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def safe_stem(name: str, default: str = "image") -> str:
    """A file name's stem made safe as a file or folder name: only ``A-Za-z0-9._-`` (others, control characters
    included, become ``_``), no leading dot (never hidden, ``.`` or ``..``), at most 100 characters, never empty
    (``default``)."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(str(name)).stem).lstrip(".")[:_NAME_MAX].rstrip(".")
    return stem or default


def target_tag(index: int, name: str) -> str:
    """File-name tag of target ``index`` (1-based): ``"<index>_<stem>"`` with :func:`safe_stem`'s rules."""
    return f"{index}_{safe_stem(name, 'target')}"


def is_result_folder(folder: str | Path) -> bool:
    """Whether ``folder`` holds a complete fmd result: a ``summary.json`` (a regular file) that parses as the JSON
    object :func:`write_prediction` writes (``format`` ``"fmd-infer"``, ``version``, ``complete``, ``source``,
    ``files``). Only such a folder (or an empty one) is ever replaced by :func:`atomic_folder`."""
    path = Path(folder) / SUMMARY_NAME
    try:
        if path.is_symlink() or not path.is_file() or path.stat().st_size > _MAX_SUMMARY_BYTES:
            return False
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return (isinstance(record, dict) and all(k in record for k in _RESULT_KEYS)
            and record["format"] == RESULT_FORMAT and record["complete"] is True
            and isinstance(record["files"], list))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _pid_alive(pid: int | None) -> bool:
    if pid is None:
        return False  # written by an older fmd without a pid in the name: stale
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except PermissionError:
        return True  # another user's live process
    except (OSError, OverflowError):
        return False  # no such process (or not a process number)
    return True


def recover_interrupted(parent: str | Path, name: str | None = None) -> list[Path]:
    """Clean up after runs killed while writing into ``parent`` (SIGKILL, power loss, a concurrent run's crash).

    :func:`atomic_folder` leaves hidden ``.<name>.partial-<pid>-*`` (an unfinished result) and
    ``.<name>.old-<pid>-*`` (the earlier result, between its two renames) folders only when its process dies.
    For those whose process is no longer alive: an ``.old-*`` holding a result is renamed back to ``<name>`` when
    no ``<name>`` exists (the earlier result is restored), and removed when ``<name>`` holds a newer result;
    ``.partial-*`` folders are removed. Folders of live processes (a concurrent run) are left alone.

    Args:
        parent: the folder holding the results (``--out``).
        name: only the leftovers of this result folder name (default: all).

    Returns:
        The result folders restored.
    """
    parent = Path(parent)
    try:
        entries = [p for p in parent.iterdir() if p.name.startswith(".")]
    except OSError:
        return []
    stale: dict[str, list[tuple[str, Path]]] = {}
    for p in entries:
        m = _STALE.match(p.name)
        if m is None or (name is not None and m["name"] != name) or p.is_symlink() or not p.is_dir():
            continue
        if _pid_alive(int(m["pid"]) if m["pid"] else None):
            continue
        stale.setdefault(m["name"], []).append((m["kind"], p))
    restored = []
    for dest_name, items in stale.items():
        dest = parent / dest_name
        olds = sorted((p for k, p in items if k == "old" and is_result_folder(p)),
                      key=lambda p: p.stat().st_mtime, reverse=True)
        if olds and not os.path.lexists(dest):
            os.rename(olds[0], dest)
            log.warning("%s: restored the earlier result that an interrupted run had moved aside", dest)
            restored.append(dest)
            olds = olds[1:]
        for p in olds if is_result_folder(dest) else []:
            shutil.rmtree(p, ignore_errors=True)  # superseded by the complete result in dest
        for k, p in items:
            if k == "partial":
                shutil.rmtree(p, ignore_errors=True)
    return restored


def _check_replaceable(dest: Path) -> None:
    if dest.name in ("", ".", "..") or dest.name.startswith("."):
        raise ValueError(f"output folder {str(dest)!r}: not a usable result folder name")
    if dest.is_symlink():
        raise ValueError(f"output {str(dest)!r} is a symbolic link; not replacing it: choose another --out")
    if dest.exists() and not dest.is_dir():
        raise ValueError(f"output {str(dest)!r} exists and is not a folder")
    if dest.is_dir() and any(dest.iterdir()) and not is_result_folder(dest):
        raise ValueError(f"output folder {str(dest)!r} exists and is not an fmd result (no valid {SUMMARY_NAME}); "
                         "not replacing it: choose another --out")


@contextlib.contextmanager
def atomic_folder(dest: str | Path) -> Iterator[Path]:
    """A temporary folder beside ``dest`` that replaces ``dest`` when the ``with`` block completes.

    On an exception (including KeyboardInterrupt, and SIGTERM, which raises :class:`fmnet.io.Terminated` here)
    the temporary folder is removed and ``dest`` is left as it was. An existing ``dest`` is replaced only when it
    is empty or holds a complete earlier result (:func:`is_result_folder`: a valid fmd ``summary.json``); anything
    else (a user's folder, a symbolic link, a file) is refused rather than deleted, before the block runs and
    again just before the replacement. Leftovers of killed runs are cleaned up first (:func:`recover_interrupted`).

    Raises:
        ValueError: ``dest`` is a file, a link, a hidden / ``.`` / ``..`` name, or a folder that is not a result.
    """
    dest = Path(dest)
    _check_replaceable(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    recover_interrupted(dest.parent, dest.name)
    _check_replaceable(dest)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    with sigterm_as_interrupt():
        tmp = dest.parent / f".{dest.name}.partial-{tag}"
        tmp.mkdir(mode=0o700)
        old = None
        try:
            yield tmp
            os.chmod(tmp, 0o777 & ~_umask())
            _check_replaceable(dest)  # the folder may have changed while the block ran
            if dest.exists():
                old = dest.parent / f".{dest.name}.old-{tag}"
                os.rename(dest, old)
            try:
                os.rename(tmp, dest)
            except BaseException:
                if old is not None and not os.path.lexists(dest):
                    os.rename(old, dest)  # put the earlier result back
                old = None
                raise
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def upsample_prediction(depth: torch.Tensor, flows: torch.Tensor, valid: torch.Tensor | None,
                        size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bring a prediction from the network's resolution to ``size = (W, H)`` (the images' own).

    Pixel centres follow docs/conventions.md (``u' = s (u + 0.5) - 0.5``, i.e. ``align_corners=False``): depth is
    interpolated bilinearly over valid pixels only (a pixel is valid when more than half of its interpolation
    weight lies on valid pixels), flow bilinearly with its vectors scaled by ``W / w`` and ``H / h``.

    Args:
        depth: ``(1, h, w)`` or ``(h, w)`` depth.
        flows: ``(N, 2, h, w)`` flows in pixels of ``(h, w)``.
        valid: ``(1, h, w)`` / ``(h, w)`` bool, or None (depth > 0).
        size: ``(W, H)``.

    Returns:
        ``(depth (1, H, W) float32 with 0 where invalid, flows (N, 2, H, W) float32, valid (1, H, W) bool)``.
    """
    import torch.nn.functional as F

    W, H = int(size[0]), int(size[1])
    d = torch.as_tensor(depth).float().reshape(1, 1, *depth.shape[-2:])
    v = (d > 0) & torch.isfinite(d) if valid is None else torch.as_tensor(valid).bool().reshape(d.shape)
    v = v & torch.isfinite(d) & (d > 0)
    fl = torch.as_tensor(flows).float()
    h, w = d.shape[-2:]
    if (h, w) == (H, W):
        return torch.where(v, d, torch.zeros_like(d))[0], fl, v[0]
    vf = v.float()
    num = F.interpolate(torch.where(v, d, torch.zeros_like(d)), size=(H, W), mode="bilinear", align_corners=False)
    den = F.interpolate(vf, size=(H, W), mode="bilinear", align_corners=False)
    v_up = den > 0.5
    d_up = torch.where(v_up, num / den.clamp_min(1e-6), torch.zeros_like(num))
    f_up = F.interpolate(fl, size=(H, W), mode="bilinear", align_corners=False)
    f_up = f_up * torch.tensor([W / w, H / h], dtype=f_up.dtype).view(1, 2, 1, 1)
    return d_up[0], f_up, v_up[0]


def _colmap_points(d: np.ndarray, valid: np.ndarray, K: np.ndarray, src: np.ndarray, flows: np.ndarray,
                   T: np.ndarray, max_points: int, max_error: float = COLMAP_MAX_ERROR):
    """Subsampled (regular grid) valid depth pixels as 3-D points, their colours and per-view observations.

    A target observes a point where the flow says (``x + w(x)``) only when the written pose and ``K`` project the
    point within ``max_error`` pixels of it (:func:`fmnet.io.consistent_observations`); points left with fewer
    than two views are dropped, so every track is one the written cameras explain.
    """
    H, W = d.shape
    n_valid = int(valid.sum())
    if max_points <= 0 or n_valid == 0 or flows.shape[0] == 0:
        return None, None, None
    stride = max(1, int(np.ceil(np.sqrt(n_valid / max_points))))
    grid = np.zeros_like(valid)
    grid[stride // 2::stride, stride // 2::stride] = True
    sel = valid & grid
    v, u = np.nonzero(sel)
    z = d[v, u].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)
    points = (rays * z).T
    colors = src[v, u]
    obs = [np.stack([u, v], 1).astype(np.float64)]
    for f in flows:  # where the flow says each point is in each target
        obs.append(np.stack([u + f[0, v, u], v + f[1, v, u]], 1).astype(np.float64))
    obs = consistent_observations(points, obs, K, T, size=(W, H), max_error=max_error)
    keep = np.stack([np.isfinite(o).all(1) for o in obs]).sum(0) >= 2
    if not keep.any():
        return None, None, None
    return points[keep], colors[keep], [o[keep] for o in obs]


#: what :func:`write_prediction` can write: everything, or the depth and poses only
WRITE_FILES = ("all", "depth")


def write_prediction(folder: str | Path, source, K, depth, flows, T_tgt_src, *, targets=None,
                     source_name: str = "source.png", target_names: Sequence[str] | None = None,
                     unit: str = "unit-length translation", depth_gt=None, valid=None,
                     summary: dict | None = None, atomic: bool = True, colmap_points: int = 20000,
                     extra: Callable[[Path], None] | None = None, files: str = "all"
                     ) -> dict[str, Path | list[Path]]:
    """Write the depth, flows, poses, point cloud and pictures of one source, then ``summary.json``.

    Args:
        folder: output folder (created, or replaced when it holds an earlier result; see :func:`atomic_folder`).
        source: ``(3, H, W)`` tensor in ``[0, 1]`` (or ``(H, W, 3)`` uint8 array); every map has its size.
        K: ``(3, 3)`` intrinsics of ``source``'s pixels.
        depth: ``(H, W)`` or ``(1, H, W)`` depth.
        flows: ``(N, 2, H, W)`` source -> target flows.
        T_tgt_src: ``(N, 4, 4)`` poses.
        targets: optional ``(N, 3, H, W)`` target images, saved beside the source.
        source_name: the source image's file name (COLMAP and TUM files name the views).
        target_names: the ``N`` target file names.
        unit: what a depth / translation of 1 means (``"metre"`` with a known baseline).
        depth_gt: optional ``(H, W)`` ground truth shown in the summary.
        valid: optional ``(H, W)`` bool: depth is written as 0 (invalid) elsewhere (default: depth > 0).
        summary: more entries for ``summary.json`` (validity statistics, warnings, the command...).
        atomic: write into a temporary folder that replaces ``folder`` when complete.
        colmap_points: at most this many 3-D points (a regular subsample of the valid pixels) in ``colmap/``,
            each observed in the source and in each target where the flow lands inside it within 2 pixels of the
            point's projection with the written pose (points seen by fewer than two views are left out); 0 = none.
        extra: called with the (temporary) folder before ``summary.json`` is written, to add more files.
        files: ``"all"`` (default): everything above; ``"depth"``: only ``depth.npy``, ``intrinsics.txt``, the poses
            (``poses.txt``, ``poses_tum.txt``) and ``summary.json``, about a ninth of the bytes at 640x480: for
            many sources, e.g. the keyframes of ``fmd reconstruct --keyframe-files depth``.

    Returns:
        Dict from the kinds above (``"depth_npy"``, ``"depth_pfm"``, ``"depth_png16"``, ``"depth_color"``,
        ``"flo"`` and ``"flow_png"`` (lists), ``"poses"``, ``"tum"``, ``"colmap"``, ``"ply"``, ``"summary"``,
        ``"summary_json"``, ``"source"``, ``"targets"``, ``"intrinsics"``) to paths (in ``folder``).
    """
    if files not in WRITE_FILES:
        raise ValueError(f"files must be one of {', '.join(WRITE_FILES)}, got {files!r}")
    folder = Path(folder)
    src = image_from_tensor(source) if hasattr(source, "detach") else np.asarray(source)
    H, W = src.shape[:2]
    d = squeeze_leading(_np(depth)).astype(np.float32)
    if d.shape != (H, W):
        raise ValueError(f"depth is {d.shape[-1]}x{d.shape[0]} but source is {W}x{H}")
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        v = squeeze_leading(_np(valid)).astype(bool)
        if v.shape != (H, W):
            raise ValueError(f"valid is {v.shape[-1]}x{v.shape[0]} but source is {W}x{H}")
        ok &= v
    d = np.where(ok, d, np.float32(0.0))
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

    def write_core(tmp: Path, out: dict) -> None:  # what every result folder holds
        np.savetxt(tmp / "intrinsics.txt", Kn, fmt="%.9g",
                   header=f"K (3x3) of the {W}x{H} images in this folder; pixel centres at integer coordinates")
        out["intrinsics"] = tmp / "intrinsics.txt"
        out["depth_npy"] = write_depth_npy(tmp / "depth.npy", d)
        out["poses"] = write_poses_txt(tmp / "poses.txt", T, names, source_name, unit)
        out["tum"] = write_tum(tmp / "poses_tum.txt", T, names, source_name)

    def write_all(tmp: Path) -> dict[str, Path | list[Path]]:
        out: dict[str, Path | list[Path]] = {}
        write_core(tmp, out)
        if files == "depth":
            return finish(tmp, out, 0)
        out["source"] = write_image(tmp / "source.png", src)
        if targets is not None:
            out["targets"] = [write_image(tmp / f"target_{tag}.png", image_from_tensor(img))
                              for tag, img in zip(tags, targets)]
        out["depth_pfm"] = write_pfm(tmp / "depth.pfm", d)
        divisor = depth_png16_divisor(d)
        out["depth_png16"], _ = write_depth_png16(tmp / f"depth_div{divisor}.png", d, divisor, unit=unit)
        out["depth_color"] = write_image(tmp / "depth_color.png", color_from_inverse_depth(d))
        out["flo"] = [write_flo(tmp / f"flow_{tag}.flo", f) for tag, f in zip(tags, fl)]
        max_mag = float(np.hypot(fl[:, 0], fl[:, 1]).max()) if fl.size else 1.0
        out["flow_png"] = [write_flow_png(tmp / f"flow_{tag}.png", f, max_mag) for tag, f in zip(tags, fl)]
        pts, cols, obs = _colmap_points(d, ok, Kn, src, fl, T, colmap_points)
        out["colmap"] = write_colmap_model(tmp / "colmap", Kn, (W, H), T, names, source_name, points=pts,
                                           colors=cols, observations=obs)
        points, colors = points_from_depth(d, Kn, src)
        out["ply"] = write_ply(tmp / "points.ply", points, colors)
        out["summary"] = write_summary(tmp / "summary.png", src, list(fl), d, depth_gt, names)
        return finish(tmp, out, 0 if pts is None else int(pts.shape[0]))

    def finish(tmp: Path, out: dict, n_colmap: int) -> dict[str, Path | list[Path]]:
        if extra is not None:
            extra(tmp)
        record = {"format": "fmd-infer", "version": 1, "complete": True, "source": source_name,
                  "targets": names, "size": [W, H], "unit": unit, "valid_fraction": float(ok.mean()),
                  "colmap_points": n_colmap, "files_written": files, **(summary or {})}
        record["files"] = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file())
        with open(tmp / SUMMARY_NAME, "w") as fh:
            fh.write(json.dumps(record, indent=2, default=_json_default) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        out["summary_json"] = tmp / SUMMARY_NAME
        return out

    if not atomic:
        folder.mkdir(parents=True, exist_ok=True)
        return write_all(folder)
    with atomic_folder(folder) as tmp:
        out = write_all(tmp)

    def moved(p):
        return [moved(x) for x in p] if isinstance(p, list) else folder / Path(p).relative_to(tmp)

    return {k: moved(v) for k, v in out.items()}


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
