"""``fmd infer``: depth, flow and relative poses for the user's own images.

Checks every input first (images, camera, poses, ``--out``, memory), then loads the model, resizes to the
network's input size (``--size`` or about the training resolution, sides multiples of 32, same aspect), runs
:meth:`fmnet.FMD.predict` once per source, brings depth, validity and flow back to the images' resolution and
writes the files of :func:`fmnet.io.write_prediction` into ``OUT/<source stem>/`` (atomically, ``summary.json``
last).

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
import tempfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from fmnet.io import (IMAGE_EXTENSIONS, default_size, intrinsics_from_colmap, list_images, parse_size, read_image,
                      read_intrinsics, read_poses_txt, resize_image, tensor_from_image, upsample_prediction,
                      write_prediction)

__all__ = ["add_parser", "run", "make_jobs", "predict_views", "translation_scales", "resolve_device",
           "network_size_for", "load_model", "check_camera_plausible", "estimate_memory", "MIN_IMAGE_SIDE"]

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

  # camera from a COLMAP model (sparse/0 or a cameras.txt / cameras.bin); its poses too
  fmd infer images/a.jpg images/b.jpg --colmap sparse/0 --out out/ --size 448x320
  fmd infer images/ --sequence --colmap sparse/0 --poses sparse/0 --out out/

output per source (OUT/<source stem>/, at the images' own resolution, written completely or not at all):
depth.npy (float32, 0 = no usable parallax), depth.pfm, depth_div<D>.png (16-bit, depth = v/D), depth_color.png,
flow_<i>_<target>.flo/.png, poses.txt (4x4 T_tgt_src: X_tgt = R X_src + t), poses_tum.txt, colmap/ (camera,
poses, coloured points), points.ply, summary.png, source.png / target_*.png / intrinsics.txt, and summary.json
(written last: validity, parallax, warnings, files).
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
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="auto",
                   help="network precision: auto (default: bf16 where the CPU has AMX bf16 or the GPU has bf16, "
                        "else fp32, logged), fp32, or bf16 (autocast; the geometry stays float32)")
    p.add_argument("--baseline", type=float, metavar="METRES",
                   help="length of the first target's translation: makes depth and poses metric")
    p.add_argument("--poses", metavar="classic|FILE|DIR",
                   help="poses that replace the network's: 'classic' (the SIFT + 8-point pipeline, per source; "
                        "targets it fails on keep the network's pose), a file of 4x4 T_tgt_src matrices, one per "
                        "target in order (the poses.txt format), or a COLMAP model folder (images found by name); "
                        "metric translations give metric depth")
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

MIN_IMAGE_SIDE = 32  # smaller images (on disk, or --size) carry too little for the network's 1/32 level
_BYTES_PER_NET_PIXEL = (600, 900)  # predict's peak memory per network pixel: (fixed, per target), small preset x1.7
_BYTES_PER_OUT_PIXEL = (40, 40)  # the full-resolution outputs: (fixed, per target)


class _Frames:
    """Reads images (small LRU cache), checks their sizes and resizes them to the network size.

    ``get`` returns the network-size image, ``original`` the image as read (for the full-resolution outputs).
    """

    def __init__(self, size: tuple[int, int] | None, pixels: int, capacity: int = 16) -> None:
        self.size_arg = size
        self.pixels = pixels
        self.capacity = capacity
        self.cache: OrderedDict[Path, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.first: tuple[Path, tuple[int, int]] | None = None
        self.net_size: tuple[int, int] | None = None
        self.sizes: dict[Path, tuple[int, int]] = {}

    def _check(self, path: Path, img: np.ndarray) -> None:
        wh = (img.shape[1], img.shape[0])
        self.sizes[path] = wh
        if min(wh) < MIN_IMAGE_SIDE:
            raise ValueError(f"image {path.name} is {wh[0]}x{wh[1]}: too small (both sides must be at least "
                             f"{MIN_IMAGE_SIDE} pixels)")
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

    def check(self, path: Path) -> None:
        """Decode ``path`` and check it (size, readability) without keeping it."""
        if path not in self.sizes:
            self._check(path, read_image(path))

    def _load(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        if path in self.cache:
            self.cache.move_to_end(path)
            return self.cache[path]
        img = read_image(path)
        self._check(path, img)
        entry = (resize_image(img, self.net_size), img)
        self.cache[path] = entry
        if len(self.cache) > self.capacity:
            self.cache.popitem(last=False)
        return entry

    def get(self, path: Path) -> np.ndarray:
        return self._load(path)[0]

    def original(self, path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
        img = self._load(path)[1]
        return img if size is None else resize_image(img, size)


def _read_camera(args, source: Path, image_size: tuple[int, int]) -> np.ndarray:
    """K of the first image's pixels (as on disk), from --intrinsics or --colmap, checked for plausibility."""
    if args.intrinsics is not None:
        K, cam_size = read_intrinsics(args.intrinsics, image_name=source.name)
    else:
        K, cam_size = intrinsics_from_colmap(args.colmap, image_name=source.name)
    if cam_size is not None and tuple(cam_size) != tuple(image_size):
        raise ValueError(f"the COLMAP camera is {cam_size[0]}x{cam_size[1]} but {source.name} is "
                         f"{image_size[0]}x{image_size[1]}: the model describes images of another size (resized or "
                         "cropped), so its intrinsics do not apply to these files")
    check_camera_plausible(K, image_size, where=args.intrinsics or args.colmap)
    return K


def check_camera_plausible(K: np.ndarray, size: tuple[int, int], where: str = "intrinsics") -> list[str]:
    """Refuse intrinsics no real camera has for an image of ``size = (W, H)``; warn on unusual ones.

    Refused: a principal point more than one image size outside the image, or a field of view above 175 or
    below 0.1 degrees. Warned (and returned): a principal point outside the image, a field of view above 150 or
    below 2 degrees, ``fx / fy`` outside ``[1/1.5, 1.5]``.

    Raises:
        ValueError: implausible intrinsics, naming the values.
    """
    W, H = size
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    fov_x = math.degrees(2 * math.atan2(W / 2, fx))
    fov_y = math.degrees(2 * math.atan2(H / 2, fy))
    what = f"intrinsics from {where} (fx={fx:.6g}, fy={fy:.6g}, cx={cx:.6g}, cy={cy:.6g}) for a {W}x{H} image"
    if not (-W <= cx <= 2 * W and -H <= cy <= 2 * H):
        raise ValueError(f"{what}: the principal point lies far outside the image; check the values and their "
                         "order (fx,fy,cx,cy, in pixels of the images on disk)")
    if max(fov_x, fov_y) > 175 or min(fov_x, fov_y) < 0.1:
        raise ValueError(f"{what}: field of view {fov_x:.3g} x {fov_y:.3g} degrees is not a camera's; are the "
                         "focal lengths in pixels of these images?")
    warnings = []
    if not (-0.5 <= cx <= W - 0.5 and -0.5 <= cy <= H - 0.5):
        warnings.append("the principal point is outside the image")
    if max(fov_x, fov_y) > 150 or min(fov_x, fov_y) < 2:
        warnings.append(f"unusual field of view {fov_x:.3g} x {fov_y:.3g} degrees")
    if not 1 / 1.5 <= fx / fy <= 1.5:
        warnings.append(f"fx / fy = {fx / fy:.3g} (non-square pixels?)")
    for w in warnings:
        log.warning("%s: %s", what, w)
    return warnings


def _camera(args, source: Path, image_size: tuple[int, int], net_size: tuple[int, int]) -> torch.Tensor:
    """K of the network-size pixels, from --intrinsics or --colmap, as ``(3, 3)`` float64."""
    from fmgeo import scale_intrinsics

    K = _read_camera(args, source, image_size)
    sx, sy = net_size[0] / image_size[0], net_size[1] / image_size[1]
    return scale_intrinsics(torch.as_tensor(K, dtype=torch.float64), float(sx), float(sy))


def _memory_available(device: torch.device) -> int | None:
    """Bytes free for the computation: CUDA's free memory, or MemAvailable of /proc/meminfo."""
    if device.type == "cuda":
        try:
            return int(torch.cuda.mem_get_info(device)[0])
        except Exception:  # noqa: BLE001 - no estimate then
            return None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def estimate_memory(net_size: tuple[int, int], image_size: tuple[int, int], targets: int) -> int:
    """Rough peak bytes of one source: the network at ``net_size`` (measured for the small preset, with margin)
    plus the full-resolution outputs at ``image_size``."""
    net = net_size[0] * net_size[1] * (_BYTES_PER_NET_PIXEL[0] + _BYTES_PER_NET_PIXEL[1] * targets)
    out = image_size[0] * image_size[1] * (_BYTES_PER_OUT_PIXEL[0] + _BYTES_PER_OUT_PIXEL[1] * targets)
    return int(net + out)


def _check_memory(net_size, image_size, targets, device) -> None:
    need = estimate_memory(net_size, image_size, targets)
    free = _memory_available(device)
    if free is not None and need > free:
        raise ValueError(f"--size {net_size[0]}x{net_size[1]} with {targets} target(s) needs about "
                         f"{need / 2**30:.1f} GiB, more than the {free / 2**30:.1f} GiB free on {device.type}; "
                         "use a smaller --size (the default is about the training resolution)")


def _check_out(out: Path) -> None:
    """``--out`` must be a folder this process can create files in; refused (one line) otherwise."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = Path(tempfile.mkdtemp(prefix=".fmd-write-test-", dir=out))
        probe.rmdir()
    except OSError as exc:
        raise ValueError(f"--out {str(out)!r} is not a writable folder ({exc.strerror or exc})") from None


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
    from fmnet.checkpoint import torch_load_file

    try:
        ckpt = torch_load_file(path, "weights")
    except ValueError:  # not a checkpoint: the model loader reports it properly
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


def _is_colmap_path(spec: str) -> bool:
    p = Path(spec)
    return p.is_dir()


def _pose_source(args: argparse.Namespace, jobs, sizes: dict[Path, tuple[int, int]] | None = None
                 ) -> tuple[object | None, object | None]:
    """``--poses``: ``(poses, classic)``; ``poses`` is ``(N, 4, 4)`` (a file, one source) or a list with one
    ``(N, 4, 4)`` per job (a COLMAP model), all checked here, before the model loads."""
    if args.poses is None:
        return None, None
    if args.poses == "classic":
        from baselines.classic import ClassicConfig, ClassicMethod

        logging.getLogger("baselines").setLevel(logging.WARNING)
        return None, ClassicMethod(ClassicConfig(depth=False))
    if _is_colmap_path(args.poses):
        from fmnet.io import colmap_relative_poses, read_colmap_model

        rec = read_colmap_model(args.poses)
        per_job = []
        for src, tgts in jobs:
            named = {p.name: sizes[p] for p in [src, *tgts]} if sizes else None
            T = colmap_relative_poses(args.poses, src.name, [p.name for p in tgts], image_sizes=named, rec=rec)
            if np.linalg.norm(T[0, :3, 3]) < 1e-9:
                raise ValueError(f"--poses {args.poses}: {src.name} and {tgts[0].name} are at the same position "
                                 "in the COLMAP model, so depth has no scale")
            per_job.append(torch.from_numpy(T))
        return per_job, None
    if args.sequence or len(jobs) != 1:
        raise ValueError("--poses FILE needs exactly one source with its targets (not --sequence); use "
                         "--poses classic or a COLMAP model folder for several sources")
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


MIN_VALID_FRACTION = 0.05  # below this share of pixels with usable parallax, the depth is flagged as unusable


IDENTICAL_MEAN_ABS = 0.5 / 255  # a target whose mean absolute difference to the source is below this is a copy


def _validity(flows: torch.Tensor, K: torch.Tensor, T: torch.Tensor, names: list[str], source: str,
              source_t: torch.Tensor | None = None, targets_t: torch.Tensor | None = None):
    """Per-pixel validity (network size) and the summary entries and warnings about the parallax.

    A pixel is valid where the flow and pose to at least one usable target triangulate it
    (:func:`fmnet.model.parallax_validity`). A target that is a copy of the source (mean absolute difference below
    half a grey level) is not usable whatever flow the network returns for it: its baseline is zero.
    """
    from fmnet.model import MIN_PARALLAX_DEG, parallax_validity

    R, t = T[:, :3, :3], T[:, :3, 3]
    f = flows[None].double()
    n = flows.shape[0]
    usable = torch.ones(n, dtype=torch.bool)
    per_target, warnings, maps = [], [], []
    for i, name in enumerate(names):
        v_i, p_i = parallax_validity(f[:, i:i + 1], K[None].double(), R[None, i:i + 1], t[None, i:i + 1])
        maps.append((v_i, p_i))
        frac = float(v_i.float().mean())
        med = float(p_i[v_i].median()) if bool(v_i.any()) else 0.0
        same = (source_t is not None and targets_t is not None
                and float((source_t - targets_t[i]).abs().mean()) < IDENTICAL_MEAN_ABS)
        if same:
            usable[i] = False
            frac = 0.0
            warnings.append(f"{source} -> {name}: the target is a copy of the source (zero baseline): it gives no "
                            "parallax and is left out of the depth's validity")
        elif frac < MIN_VALID_FRACTION:
            warnings.append(f"{source} -> {name}: no usable parallax ({frac:.1%} of pixels reach "
                            f"{MIN_PARALLAX_DEG} deg): a copy of the source, a pure rotation or too short a baseline")
        per_target.append({"name": name, "valid_fraction": frac, "median_parallax_deg": med,
                           "identical_to_source": bool(same)})
    valid = torch.zeros_like(maps[0][0])
    parallax = torch.zeros_like(maps[0][1])
    for ok, (v_i, p_i) in zip(usable.tolist(), maps):  # the union over the usable targets
        if ok:
            valid, parallax = valid | v_i, torch.maximum(parallax, torch.where(v_i, p_i, torch.zeros_like(p_i)))
    frac = float(valid.float().mean())
    if frac < MIN_VALID_FRACTION:
        warnings.append(f"{source}: the motion gives no usable parallax ({frac:.1%} of pixels): its depth is "
                        "marked invalid (0) nearly everywhere; use targets taken from other positions")
    for w in warnings:
        log.warning("%s", w)
    info = {"valid_fraction_network": frac, "usable_parallax": frac >= MIN_VALID_FRACTION,
            "min_parallax_deg": MIN_PARALLAX_DEG,
            "median_parallax_deg": float(parallax[valid].median()) if bool(valid.any()) else 0.0,
            "per_target": per_target}
    return valid[0], info, warnings


def run(args: argparse.Namespace) -> int:
    """Run ``fmd infer`` with parsed arguments; returns the exit code."""
    from tqdm import tqdm

    from fmgeo import rotation_error_deg, scale_intrinsics

    if args.baseline is not None and not (math.isfinite(args.baseline) and args.baseline > 0):
        raise ValueError(f"--baseline must be a positive length, got {args.baseline}")
    if args.neighbours is not None and not args.sequence:
        raise ValueError("--neighbours only applies with --sequence")
    if args.size is not None and min(args.size) < MIN_IMAGE_SIDE:
        raise ValueError(f"--size {args.size[0]}x{args.size[1]}: both sides must be at least {MIN_IMAGE_SIDE}")
    neighbours = 2 if args.neighbours is None else args.neighbours
    jobs = make_jobs(args.images, source=args.source, sequence=args.sequence, neighbours=neighbours,
                     pattern=args.glob)
    # every input is checked before the model loads: the camera, every image, the poses, the output folder
    if args.intrinsics is not None:
        read_intrinsics(args.intrinsics, image_name=jobs[0][0].name)
    else:
        intrinsics_from_colmap(args.colmap, image_name=jobs[0][0].name)
    device = resolve_device(args.device)
    train_size = network_size_for(args.weights)
    pixels = train_size[0] * train_size[1] if train_size else DEFAULT_PIXELS
    frames = _Frames(args.size, pixels, capacity=2 * neighbours + 4)
    for path in dict.fromkeys(p for src, tgts in jobs for p in (src, *tgts)):
        frames.check(path)
    K_disk = _read_camera(args, jobs[0][0], frames.first[1])
    pose_file, classic = _pose_source(args, jobs, frames.sizes)
    max_targets = max(len(t) for _, t in jobs)
    biggest = max(frames.sizes.values(), key=lambda s: s[0] * s[1])
    _check_memory(frames.net_size, biggest, max_targets, device)
    out_root = Path(args.out)
    _check_out(out_root)
    from fmnet.train.export import load_any_model

    model = load_any_model(args.weights, device=device)
    model.default_precision = args.precision  # FMD.predict's precision (fmnet/precision.py)
    metric = args.baseline is not None or pose_file is not None
    unit = "metre" if metric else "unit-length translation"
    poses_from = ("network" if args.poses is None else "classic" if classic is not None else
                  "colmap" if isinstance(pose_file, list) else "file")
    depth_unit = ("metres" if args.baseline is not None else "units of the --poses translations"
                  if pose_file is not None else "units of the first target's translation")
    net_w, net_h = frames.net_size
    W0, H0 = frames.first[1]
    K_net = scale_intrinsics(torch.as_tensor(K_disk, dtype=torch.float64), net_w / W0, net_h / H0)
    rows, all_warnings = [], 0
    for k, ((src, tgts), folder) in enumerate(tqdm(list(zip(jobs, _folder_names(jobs))), desc="fmd infer",
                                                   unit="source", disable=args.quiet)):
        src_img = frames.get(src)
        tgt_imgs = [frames.get(p) for p in tgts]
        source_t, targets_t = tensor_from_image(src_img), tensor_from_image(np.stack(tgt_imgs))
        job_poses = pose_file[k] if isinstance(pose_file, list) else pose_file
        T_known, known, scale = _known_poses(args, job_poses, classic, source_t, targets_t, K_net)
        depth, flows, T = predict_views(model, source_t, targets_t, K_net, baseline=args.baseline or scale,
                                        T_known=T_known, known=known)
        names = [p.name for p in tgts]
        valid, info, warnings = _validity(flows, K_net, T, names, src.name, source_t, targets_t)
        all_warnings += len(warnings)
        # full resolution: the source's own size, its K, the targets resized to it where they differ
        W, H = frames.sizes[src]
        K_full = scale_intrinsics(torch.as_tensor(K_disk, dtype=torch.float64), W / W0, H / H0)
        depth_full, flows_full, valid_full = upsample_prediction(depth, flows, valid, (W, H))
        src_full = tensor_from_image(frames.original(src))
        tgt_full = tensor_from_image(np.stack([frames.original(p, (W, H)) for p in tgts]))
        R = T[:, :3, :3]
        angles = rotation_error_deg(R, torch.eye(3, dtype=R.dtype).expand_as(R))
        for entry, a, M in zip(info["per_target"], angles, T):
            entry.update(rotation_deg=float(a), translation=M[:3, 3].tolist())
        summary = {"image_size": [W, H], "network_size": [net_w, net_h], "poses_from": poses_from,
                   "depth_unit": depth_unit, "warnings": warnings, **info}
        write_prediction(out_root / folder, src_full, K_full, depth_full, flows_full, T, targets=tgt_full,
                         source_name=src.name, target_names=names, unit=unit, valid=valid_full, summary=summary)
        d = depth_full[valid_full]
        rows.append((src.name, len(tgts), float(d.median()) if d.numel() else float("nan"),
                     f"{float(valid_full.float().mean()):.0%}", " ".join(f"{float(a):.1f}" for a in angles),
                     str(out_root / folder)))
    if not args.quiet:
        _print_table(rows, depth_unit, frames.net_size, frames.first[1])
    return 0


def _print_table(rows, unit: str, size: tuple[int, int], image_size: tuple[int, int] | None = None) -> None:
    at = f" (outputs at the images' {image_size[0]}x{image_size[1]})" if image_size else ""
    print(f"fmd infer: {len(rows)} source(s), network at {size[0]}x{size[1]}{at}; depth in {unit}")
    header = ("source", "targets", "median depth", "valid", "rotation to each target (deg)", "written to")
    cells = [[r[0], str(r[1]), f"{r[2]:.3g}", r[3], r[4], r[5]] for r in rows]
    widths = [max(len(header[k]), *(len(c[k]) for c in cells)) for k in range(len(header))]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for c in cells:
        print("  ".join(x.ljust(w) for x, w in zip(c, widths)))
