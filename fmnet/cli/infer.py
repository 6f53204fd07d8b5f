"""``fmd infer``: depth, flow and relative poses for the user's own images.

Reads the images and the camera, resizes to the network's input size (``--size`` or about the training
resolution, sides multiples of 32, same aspect), runs :meth:`fmnet.FMD.predict` once per source and writes the
files of :func:`fmnet.io.write_prediction` into ``OUT/<source stem>/``.

Scale: depth and translations are in units of the first target's translation (whose length is 1) or, with
``--baseline B``, in the units of ``B`` (metres). The network predicts every target's translation with unit length;
the lengths of the second and later targets' translations are then recovered from the depth and their flow by least
squares, so that all poses written share the depth's scale.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from fmnet.io import (IMAGE_EXTENSIONS, default_size, intrinsics_from_colmap, list_images, parse_size, read_image,
                      read_intrinsics, read_poses_txt, resize_image, tensor_from_image, write_prediction)

__all__ = ["add_parser", "run", "make_jobs", "predict_views", "translation_scales", "resolve_device",
           "network_size_for", "load_model"]

log = logging.getLogger("fmd.infer")

EPILOG = """\
examples:
  # two views, intrinsics as numbers (fx,fy,cx,cy in pixels of the images as they are on disk)
  fmd infer left.png right.png --intrinsics 525,525,319.5,239.5 --out out/

  # a source and three targets, K from a text file (fx fy cx cy, or a 3x3 / 4x4 matrix)
  fmd infer src.jpg t1.jpg t2.jpg t3.jpg --intrinsics K.txt --out out/

  # every image of a folder: the first is the source (or name it with --source)
  fmd infer frames/ --source frame_0010.png --intrinsics K.txt --out out/

  # a video: every frame is a source, its 2 nearest frames the targets; metric depth from a known 0.1 m baseline
  fmd infer frames/ --sequence --neighbours 2 --intrinsics 585,585,320,240 --baseline 0.1 --out out/

  # only some files of a mixed folder (here 7-Scenes colour frames beside their depth maps)
  fmd infer seq-01/ --glob '*.color.png' --sequence --intrinsics 585,585,319.5,239.5 --out out/

  # the classic SIFT + 8-point pipeline's poses in place of the network's (the network then estimates flow
  # and depth along the epipolar lines of those poses)
  fmd infer src.png t1.png t2.png --intrinsics K.txt --poses classic --out out/

  # known poses (odometry, COLMAP...): one 4x4 T_tgt_src per target, as written to poses.txt; depth and poses
  # come out in the units of the file's translations
  fmd infer src.png t1.png --intrinsics K.txt --poses my_poses.txt --out out/

  # camera from a COLMAP model (sparse/0 or a cameras.txt / cameras.bin)
  fmd infer images/a.jpg images/b.jpg --colmap sparse/0 --out out/ --size 448x320

output per source (OUT/<source stem>/): depth.npy (float32), depth.pfm, depth_div<D>.png (16-bit, depth = v/D),
depth_color.png, flow_<i>_<target>.flo/.png, poses.txt (4x4 T_tgt_src: X_tgt = R X_src + t), poses_tum.txt,
colmap/, points.ply, summary.png, plus source.png / target_*.png / intrinsics.txt at the network's resolution.
"""

DEFAULT_PIXELS = 320 * 256
DESCRIPTION = ("Estimate depth, optical flow and relative poses for your own images with the FMD network: one "
               "source image, one or more target images of the same static scene, and the camera intrinsics.")


def add_parser(subparsers, name: str = "infer", help: str | None = None) -> argparse.ArgumentParser:
    """Register ``fmd infer`` on an argparse subparsers object and set ``func``."""
    p = subparsers.add_parser(name, help=help, description=DESCRIPTION,
                              epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="+", metavar="IMAGE",
                   help="SOURCE TARGET [TARGET ...], or one folder of images, or (with --sequence) frames")
    cam = p.add_mutually_exclusive_group(required=True)
    cam.add_argument("--intrinsics", metavar="fx,fy,cx,cy|FILE",
                     help="pixels of the images on disk: 4 numbers, or a file with 'fx fy cx cy', a 3x3/4x4 "
                          "matrix, or a COLMAP cameras.txt/.bin")
    cam.add_argument("--colmap", metavar="DIR", help="COLMAP model folder; the camera of the source image is used")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (one sub-folder per source)")
    p.add_argument("--weights", metavar="PATH", help="an FMD.save file, a training checkpoint or a run folder "
                   "(default: the shipped fmnet/weights/fmd_default.pt)")
    p.add_argument("--size", metavar="WxH", type=parse_size,
                   help="network input size (default: about the training resolution, multiples of 32, same aspect)")
    p.add_argument("--device", default=None, metavar="cpu|cuda", help="default: cuda when available, else cpu")
    p.add_argument("--baseline", type=float, metavar="METRES",
                   help="length of the first target's translation: makes depth and poses metric")
    p.add_argument("--poses", metavar="classic|FILE",
                   help="poses that replace the network's: 'classic' (the SIFT + 8-point pipeline, per source; "
                        "targets it fails on keep the network's pose) or a file of 4x4 T_tgt_src matrices, one per "
                        "target in order (the poses.txt format); metric translations give metric depth")
    p.add_argument("--source", metavar="NAME", help="with a folder: the file name of the source (default: first)")
    p.add_argument("--glob", metavar="PATTERN", help="with a folder: only the images whose name matches, e.g. "
                   "'*.color.jpg'")
    p.add_argument("--sequence", action="store_true",
                   help="every image is a source in turn, its --neighbours nearest frames the targets")
    p.add_argument("--neighbours", type=int, default=None, metavar="K",
                   help="targets per source with --sequence (default: 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages, only warnings and errors")
    p.set_defaults(func=run)
    return p


# ----------------------------------------------------------------------------------------------------------------
# jobs: which images are sources and which are their targets

def _expand(paths: list[str], pattern: str | None = None) -> list[Path]:
    if len(paths) == 1 and Path(paths[0]).is_dir():
        return list_images(paths[0], pattern)
    if pattern is not None:
        raise ValueError("--glob only applies to a folder")
    out = []
    for p in paths:
        path = Path(p)
        if path.is_dir():
            raise ValueError(f"{p!r} is a folder: give either one folder or a list of image files")
        if not path.is_file():
            raise FileNotFoundError(f"image {p!r} does not exist")
        if path.suffix.lower() not in IMAGE_EXTENSIONS:
            log.warning("%s: unusual image suffix %r, trying to read it anyway", path.name, path.suffix)
        out.append(path)
    return out


def make_jobs(images: list[str], source: str | None = None, sequence: bool = False, neighbours: int = 2,
              pattern: str | None = None) -> list[tuple[Path, list[Path]]]:
    """Turn the positional arguments into ``(source, targets)`` pairs.

    Args:
        images: ``SOURCE TARGET ...`` files, or one folder.
        source: with a folder, the file name of the source (default: the first image in natural order).
        sequence: every image is a source; its ``neighbours`` nearest frames (by position, earlier first on ties)
            are its targets.
        neighbours: targets per source in sequence mode.
        pattern: with a folder, a glob on file names selecting its images (``"*.color.jpg"``).

    Raises:
        FileNotFoundError: a missing image or folder.
        ValueError: fewer than two images, a source that is also a target, ``--source`` not in the folder.
    """
    paths = _expand(images, pattern)
    if len(paths) < 2:
        raise ValueError(f"need at least two images (a source and a target), got {len(paths)}: "
                         f"{', '.join(p.name for p in paths)}")
    if len({p.resolve() for p in paths}) != len(paths):
        dup = sorted({p.name for p in paths if sum(q.resolve() == p.resolve() for q in paths) > 1})
        raise ValueError(f"image(s) given more than once: {', '.join(dup)}")
    if sequence:
        if source is not None:
            raise ValueError("--source and --sequence exclude each other (in sequence mode every frame is a source)")
        if neighbours < 1:
            raise ValueError(f"--neighbours must be at least 1, got {neighbours}")
        k = min(neighbours, len(paths) - 1)
        jobs = []
        for i, p in enumerate(paths):
            order = sorted((j for j in range(len(paths)) if j != i), key=lambda j: (abs(j - i), j))[:k]
            jobs.append((p, [paths[j] for j in order]))  # nearest first: --baseline refers to the nearest
        return jobs
    if source is not None:
        if not (len(images) == 1 and Path(images[0]).is_dir()):
            raise ValueError("--source only applies to a folder; with files, the first file is the source")
        match = [p for p in paths if p.name == source or str(p) == source]
        if not match:
            raise ValueError(f"--source {source!r} is not an image of {images[0]!r} "
                             f"(images: {', '.join(p.name for p in paths[:10])}{' ...' if len(paths) > 10 else ''})")
        src = match[0]
        return [(src, [p for p in paths if p != src])]
    return [(paths[0], paths[1:])]


# ----------------------------------------------------------------------------------------------------------------
# images and camera

class _Frames:
    """Reads images once (small LRU cache), checks their sizes and resizes them to the network size."""

    def __init__(self, size: tuple[int, int] | None, pixels: int, capacity: int = 16) -> None:
        self.size_arg = size
        self.pixels = pixels
        self.capacity = capacity
        self.cache: OrderedDict[Path, np.ndarray] = OrderedDict()
        self.first: tuple[Path, tuple[int, int]] | None = None
        self.net_size: tuple[int, int] | None = None

    def get(self, path: Path) -> np.ndarray:
        if path in self.cache:
            self.cache.move_to_end(path)
            return self.cache[path]
        img = read_image(path)
        wh = (img.shape[1], img.shape[0])
        if self.first is None:
            self.first = (path, wh)
            self.net_size = self.size_arg or default_size(*wh, pixels=self.pixels)
        elif wh != self.first[1]:
            (p0, (w0, h0)), (w, h) = self.first, wh
            listing = f"{p0.name} {w0}x{h0}, {path.name} {w}x{h}"
            if self.size_arg is None:
                raise ValueError(f"images have different sizes ({listing}); give --size WxH to resize them all "
                                 "(only possible when their aspect ratios agree)")
            if max(w / h, w0 / h0) / min(w / h, w0 / h0) > 1.01:
                raise ValueError(f"images have different sizes and aspect ratios ({listing}); resizing would "
                                 "distort them differently, so they cannot share one camera")
        out = resize_image(img, self.net_size)
        self.cache[path] = out
        if len(self.cache) > self.capacity:
            self.cache.popitem(last=False)
        return out


def _camera(args, source: Path, image_size: tuple[int, int], net_size: tuple[int, int]) -> torch.Tensor:
    """K of the network-size pixels, from --intrinsics or --colmap, as ``(3, 3)`` float64."""
    from fmgeo import scale_intrinsics

    if args.intrinsics is not None:
        K, cam_size = read_intrinsics(args.intrinsics, image_name=source.name)
    else:
        K, cam_size = intrinsics_from_colmap(args.colmap, image_name=source.name)
    ref = cam_size or image_size
    if cam_size is not None and cam_size != image_size:
        a_cam, a_img = cam_size[0] / cam_size[1], image_size[0] / image_size[1]
        if max(a_cam, a_img) / min(a_cam, a_img) > 1.01:
            raise ValueError(f"the COLMAP camera is {cam_size[0]}x{cam_size[1]} but {source.name} is "
                             f"{image_size[0]}x{image_size[1]} (another aspect ratio): wrong camera or cropped images")
        log.info("COLMAP camera is %dx%d, images %dx%d: K rescaled", *cam_size, *image_size)
    sx, sy = net_size[0] / ref[0], net_size[1] / ref[1]
    return scale_intrinsics(torch.as_tensor(K, dtype=torch.float64), float(sx), float(sy))


# ----------------------------------------------------------------------------------------------------------------
# model

def resolve_device(name: str | None) -> torch.device:
    """``None``/``"auto"`` -> cuda when available else cpu; ``"cuda"`` without a GPU is a ValueError."""
    if name in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda") and not str(name).startswith("cuda:"):
        raise ValueError(f"--device must be cpu or cuda, got {name!r}")
    if str(name).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: no CUDA device available (use --device cpu)")
    return torch.device(name)


def _size_from(value) -> tuple[int, int] | None:
    if isinstance(value, str):
        try:
            return parse_size(value)
        except ValueError:
            return None
    if isinstance(value, (list, tuple)) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value):
        return int(value[0]), int(value[1])
    return None


def _size_in(d) -> tuple[int, int] | None:
    """``size``/``train_size``/``image_size`` of a dict, or of its ``data`` / ``train`` / ``config`` sub-dicts."""
    if not isinstance(d, dict):
        return None
    for key in ("size", "train_size", "image_size"):
        size = _size_from(d.get(key))
        if size is not None:
            return size
    for key in ("data", "train", "config"):
        size = _size_in(d.get(key)) if isinstance(d.get(key), dict) else None
        if size is not None:
            return size
    return None


def _weights_file(weights: str | Path | None) -> Path:
    import fmnet

    path = Path(weights) if weights is not None else fmnet.DEFAULT_WEIGHTS
    if path.is_dir():  # a training run folder, as `fmd eval --weights` takes
        best = path / "checkpoints" / "best.pt"
        path = best if best.is_file() else path / "checkpoints" / "last.pt"
    return path


def network_size_for(weights: str | Path | None) -> tuple[int, int] | None:
    """The ``(W, H)`` a checkpoint was trained at, or ``None`` when nothing records it.

    Looked up in the ``.json`` record that ``fmd train --export`` writes beside the weights
    (``config.data.size``), in the checkpoint's ``extra`` (``size``, ``train_size`` or ``image_size``) and, for a
    training checkpoint or run folder, in its training config.
    """
    path = _weights_file(weights)
    record = path.with_suffix(".json")
    if record.is_file():
        try:
            size = _size_in(json.loads(record.read_text()).get("config"))
        except (ValueError, AttributeError):
            size = None
        if size is not None:
            return size
    if not path.is_file():
        return None
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # not a checkpoint: the model loader reports it properly
        return None
    if not isinstance(ckpt, dict):
        return None
    return _size_in(ckpt.get("extra")) or _size_in(ckpt.get("config") if ckpt.get("kind") == "fmd-train" else None)


def load_model(weights: str | Path | None, device: torch.device):
    """An FMD in eval mode and its training size: ``(model, (W, H) or None)``.

    ``weights`` is an ``FMD.save`` file, a training checkpoint, a ``fmd train`` run folder, or ``None`` for the
    shipped weights (``fmnet.load()``); a missing file raises FileNotFoundError naming it.
    """
    from fmnet.train.export import load_any_model

    return load_any_model(weights, device=device), network_size_for(weights)


# ----------------------------------------------------------------------------------------------------------------
# scale of the second and later targets' translations

def translation_scales(depth: torch.Tensor, flows: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                       t: torch.Tensor, max_pixels: int = 20000) -> torch.Tensor:
    """Per target, the factor ``s`` making ``s t`` agree with the depth and the flow (least squares).

    The target pixel of a source pixel with 3-D point ``X`` is ``x + w = pi(K (R X + s t))``; writing
    ``a = K R X`` and ``b = K t``, each coordinate gives the linear equation ``s (b_u - u b_z) = u a_z - a_u``
    (same for v). ``s`` is solved over valid pixels, then once more without the residuals above 3 median absolute
    deviations.

    Args:
        depth: ``(1, H, W)`` source depth (0 = invalid).
        flows: ``(N, 2, H, W)`` source -> target flow in pixels.
        K: ``(3, 3)`` intrinsics.
        R: ``(N, 3, 3)`` rotations, ``t``: ``(N, 3)`` translations of ``T_tgt_src``.
        max_pixels: pixels used (an even subsample of the valid ones).

    Returns:
        ``(N,)`` float64 factors; 1 for a target where the problem is degenerate (no valid pixel, or translation
        along every ray).
    """
    from fmgeo import pixel_grid, unproject_depth

    d = depth.detach().double().cpu().reshape(1, 1, *depth.shape[-2:])
    Kd = K.detach().double().cpu().reshape(1, 3, 3)
    H, W = d.shape[-2:]
    X = unproject_depth(d, Kd)[0].reshape(3, -1)  # (3, HW)
    valid = (d.reshape(-1) > 0) & torch.isfinite(d.reshape(-1))
    idx = valid.nonzero().squeeze(1)
    if idx.numel() > max_pixels:
        idx = idx[torch.linspace(0, idx.numel() - 1, max_pixels).long()]
    grid = pixel_grid(H, W, dtype=torch.float64).reshape(2, -1)
    scales = torch.ones(flows.shape[0], dtype=torch.float64)
    if idx.numel() < 10:
        return scales
    for i in range(flows.shape[0]):
        xt = grid[:, idx] + flows[i].detach().double().cpu().reshape(2, -1)[:, idx]  # (2, M)
        a = Kd[0] @ R[i].detach().double().cpu() @ X[:, idx]  # (3, M)
        b = Kd[0] @ t[i].detach().double().cpu().reshape(3, 1)  # (3, 1)
        c = torch.cat([b[0] - xt[0] * b[2], b[1] - xt[1] * b[2]])
        e = torch.cat([xt[0] * a[2] - a[0], xt[1] * a[2] - a[1]])
        ok = torch.isfinite(c) & torch.isfinite(e)
        c, e = c[ok], e[ok]
        for _ in range(2):
            den = (c * c).sum()
            if not den > 1e-9 * max(c.numel(), 1):
                break
            s = (c * e).sum() / den
            r = (c * s - e).abs()
            mad = r.median()
            keep = r <= 3.0 * mad + 1e-12
            scales[i] = s
            c, e = c[keep], e[keep]
        if not (math.isfinite(float(scales[i])) and float(scales[i]) > 0):
            log.warning("translation %d: its length is not recoverable from depth and flow (got %.3g); kept 1",
                        i + 1, float(scales[i]))
            scales[i] = 1.0
    return scales


# ----------------------------------------------------------------------------------------------------------------

def predict_views(model, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                  baseline: float | None = None, T_known: torch.Tensor | None = None,
                  known: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run ``model.predict`` on one source and put all its outputs on one scale.

    The first target's translation has length 1 (``baseline`` with ``baseline`` given) and the depth is in the
    same unit; the other targets' translations are scaled by :func:`translation_scales`, except known ones, which
    keep their length relative to the first target's.

    Args:
        model: an :class:`fmnet.FMD`.
        source: ``(3, H, W)`` in ``[0, 1]``; ``targets``: ``(N, 3, H, W)``; ``K``: ``(3, 3)`` of these pixels.
        baseline: length of the first target's translation (metres), or ``None``.
        T_known: optional ``(N, 4, 4)`` poses ``T_tgt_src`` replacing the network's where ``known``.
        known: optional ``(N,)`` bool (default: all of ``T_known``).

    Returns:
        ``(depth (1, H, W) float32, flows (N, 2, H, W) float32, T_tgt_src (N, 4, 4) float64)`` on the CPU.
    """
    device = next(model.parameters()).device
    extra = {}
    n = targets.shape[0]
    if T_known is not None:
        if tuple(T_known.shape) != (n, 4, 4):
            raise ValueError(f"known poses: expected ({n}, 4, 4) for {n} target(s), got {tuple(T_known.shape)}")
        known = torch.ones(n, dtype=torch.bool) if known is None else known.bool().reshape(n)
        if not bool(torch.isfinite(T_known[known]).all()):
            raise ValueError("known poses contain non-finite values")
        extra = {"T_tgt_src": T_known[None].float().to(device), "pose_known": known[None].to(device)}
    res = model.predict(source[None].to(device), targets[None].to(device), K[None].float().to(device), **extra)
    depth, flows = res.depth[0].float().cpu(), res.flows[0].float().cpu()
    R, t = res.R[0].double().cpu(), res.t[0].double().cpu()
    unit = t[0].norm().clamp_min(1e-12)
    t = t / unit  # the first target's translation is the unit
    if T_known is not None and bool(known[0]):
        depth = depth / float(unit)  # the network returned depth in the units of the known translation
    if t.shape[0] > 1:  # the first target fixes the scale; the others are fitted to the depth
        fit = torch.ones(n, dtype=torch.bool) if T_known is None or not bool(known[0]) else ~known
        fit[0] = False
        scales = torch.ones(n, dtype=torch.float64)
        if bool(fit.any()):
            scales[fit] = translation_scales(depth, flows[fit], K, R[fit], t[fit])
        t = t * scales[:, None]
    if baseline is not None:
        depth, t = depth * float(baseline), t * float(baseline)
    T = torch.eye(4, dtype=torch.float64).repeat(t.shape[0], 1, 1)
    T[:, :3, :3], T[:, :3, 3] = R, t
    return depth, flows, T


def _folder_names(jobs: list[tuple[Path, list[Path]]]) -> list[str]:
    names, seen = [], {}
    for src, _ in jobs:
        stem = src.stem
        seen[stem] = seen.get(stem, 0) + 1
        names.append(stem if seen[stem] == 1 else f"{stem}_{seen[stem]}")
    return names


def _pose_source(args: argparse.Namespace, jobs) -> tuple[torch.Tensor | None, object | None]:
    """``--poses``: the poses read from a file (checked against the job) or the classic pipeline (or neither)."""
    if args.poses is None:
        return None, None
    if args.poses == "classic":
        from baselines.classic import ClassicConfig, ClassicMethod

        logging.getLogger("baselines").setLevel(logging.WARNING)
        return None, ClassicMethod(ClassicConfig(depth=False))
    if args.sequence or len(jobs) != 1:
        raise ValueError("--poses FILE needs exactly one source with its targets (not --sequence); use "
                         "--poses classic for several sources")
    _, T = read_poses_txt(args.poses)
    n = len(jobs[0][1])
    if T.shape[0] != n:
        raise ValueError(f"--poses {args.poses}: {T.shape[0]} pose(s) for {n} target(s)")
    if np.linalg.norm(T[0, :3, 3]) < 1e-9:
        raise ValueError(f"--poses {args.poses}: the first target's translation is zero, so depth has no scale")
    return torch.from_numpy(T), None


def _known_poses(args, pose_file, classic, source_t, targets_t, K):
    """``(T_known (N,4,4) | None, known (N,) | None, scale | None)`` for one source."""
    if pose_file is not None:
        return pose_file, None, float(pose_file[0, :3, 3].norm())
    if classic is None:
        return None, None, None
    res = classic(source_t, targets_t, K.float())
    per_target = (res.get("info") or {}).get("targets") or []
    known = torch.tensor([not p.get("failed", True) for p in per_target], dtype=torch.bool)
    if not bool(known.any()):
        log.warning("--poses classic failed on every target; using the network's poses")
        return None, None, None
    if not bool(known.all()):
        log.warning("--poses classic failed on %d of %d target(s); those keep the network's pose",
                    int((~known).sum()), known.numel())
    T = torch.eye(4, dtype=torch.float64).repeat(known.numel(), 1, 1)
    T[:, :3, :3], T[:, :3, 3] = res["R"].double(), res["t"].double()
    return T, known, None


def run(args: argparse.Namespace) -> int:
    """Run ``fmd infer`` with parsed arguments; returns the exit code."""
    from tqdm import tqdm

    from fmgeo import rotation_error_deg

    if args.baseline is not None and not (math.isfinite(args.baseline) and args.baseline > 0):
        raise ValueError(f"--baseline must be a positive length, got {args.baseline}")
    if args.neighbours is not None and not args.sequence:
        raise ValueError("--neighbours only applies with --sequence")
    neighbours = 2 if args.neighbours is None else args.neighbours
    jobs = make_jobs(args.images, source=args.source, sequence=args.sequence, neighbours=neighbours,
                     pattern=args.glob)
    if args.intrinsics is not None:  # fail early on a bad camera, before loading the model
        read_intrinsics(args.intrinsics, image_name=jobs[0][0].name)
    else:
        intrinsics_from_colmap(args.colmap, image_name=jobs[0][0].name)
    device = resolve_device(args.device)
    train_size = network_size_for(args.weights)
    pixels = train_size[0] * train_size[1] if train_size else DEFAULT_PIXELS
    frames = _Frames(args.size, pixels, capacity=2 * neighbours + 4)
    for path in [jobs[0][0], *jobs[0][1]]:  # unreadable or mismatched images fail before the model loads
        frames.get(path)
    pose_file, classic = _pose_source(args, jobs)
    from fmnet.train.export import load_any_model

    model = load_any_model(args.weights, device=device)
    out_root = Path(args.out)
    metric = args.baseline is not None or pose_file is not None
    unit = "metre" if metric else "unit-length translation"
    depth_unit = ("metres" if args.baseline is not None else "units of the --poses file's translations"
                  if pose_file is not None else "units of the first target's translation")
    rows = []
    for (src, tgts), folder in tqdm(list(zip(jobs, _folder_names(jobs))), desc="fmd infer", unit="source",
                                    disable=args.quiet):
        src_img = frames.get(src)
        tgt_imgs = [frames.get(p) for p in tgts]
        K = _camera(args, src, frames.first[1], frames.net_size)
        source_t, targets_t = tensor_from_image(src_img), tensor_from_image(np.stack(tgt_imgs))
        T_known, known, scale = _known_poses(args, pose_file, classic, source_t, targets_t, K)
        depth, flows, T = predict_views(model, source_t, targets_t, K, baseline=args.baseline or scale,
                                        T_known=T_known, known=known)
        R = T[:, :3, :3]
        write_prediction(out_root / folder, source_t, K, depth, flows, T, targets=targets_t,
                         source_name=src.name, target_names=[p.name for p in tgts], unit=unit)
        d = depth[depth > 0]
        angles = rotation_error_deg(R, torch.eye(3, dtype=R.dtype).expand_as(R))
        rows.append((src.name, len(tgts), float(d.median()) if d.numel() else float("nan"),
                     " ".join(f"{float(a):.1f}" for a in angles), str(out_root / folder)))
    if not args.quiet:
        _print_table(rows, depth_unit, frames.net_size)
    return 0


def _print_table(rows, unit: str, size: tuple[int, int]) -> None:
    print(f"fmd infer: {len(rows)} source(s) at {size[0]}x{size[1]}; depth in {unit}")
    header = ("source", "targets", "median depth", "rotation to each target (deg)", "written to")
    widths = [max(len(header[k]), *(len(str(r[k]) if k != 2 else f"{r[k]:.3g}") for r in rows)) for k in range(5)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for r in rows:
        cells = [r[0], str(r[1]), f"{r[2]:.3g}", r[3], r[4]]
        print("  ".join(c.ljust(w) for c, w in zip(cells, widths)))
