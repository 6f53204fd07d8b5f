"""Which images are sources and which are their targets, and reading them at the network's size.

A job is ``(source, targets)``: files (the first is the source), one folder (its first image, or a named one, is
the source), or a sequence (every frame is a source, its nearest frames its targets).
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fmnet.io import (IMAGE_EXTENSIONS, default_size, is_result_folder, list_images, read_image, resize_image,
                      safe_stem)
from fmnet.io.outputs import SUMMARY_NAME
from fmnet.pipeline.options import DEFAULT_NEIGHBOURS, MIN_IMAGE_SIDE

__all__ = ["make_jobs", "folder_names", "FrameCache", "Job"]

log = logging.getLogger("fmnet.pipeline")

Job = tuple[Path, list[Path]]  # (source, targets)


def _as_list(images: str | os.PathLike | Sequence[str | os.PathLike]) -> list[str | os.PathLike]:
    return [images] if isinstance(images, (str, os.PathLike)) else list(images)


def _expand(paths: list, pattern: str | None = None) -> list[Path]:
    if len(paths) == 1 and Path(paths[0]).is_dir():
        return list_images(paths[0], pattern)
    if pattern is not None:
        raise ValueError("--glob only applies to a folder")
    out = []
    for p in paths:
        path = Path(p)
        if path.is_dir():
            raise ValueError(f"{str(p)!r} is a folder: give either one folder or a list of image files")
        if not path.is_file():
            raise FileNotFoundError(f"image {str(p)!r} does not exist")
        if path.suffix.lower() not in IMAGE_EXTENSIONS:
            log.warning("%s: unusual image suffix %r, trying to read it anyway", path.name, path.suffix)
        out.append(path)
    return out


def make_jobs(images: str | os.PathLike | Sequence[str | os.PathLike], source: str | None = None,
              sequence: bool = False, neighbours: int = DEFAULT_NEIGHBOURS,
              pattern: str | None = None) -> list[Job]:
    """Turn image files or a folder into ``(source, targets)`` pairs.

    Args:
        images: ``SOURCE TARGET ...`` files, or one folder (a single path may be given as is).
        source: with a folder, the file name of the source (default: the first image in natural order).
        sequence: every image is a source; its ``neighbours`` nearest frames (by position, earlier first on ties)
            are its targets, nearest first.
        neighbours: targets per source in sequence mode.
        pattern: with a folder, a glob on file names selecting its images (``"*.color.jpg"``).

    Returns:
        One ``(source, [target, ...])`` of paths per source.

    Raises:
        FileNotFoundError: a missing image or folder.
        ValueError: fewer than two images, an image given twice, ``source`` not in the folder, ``source`` with
            files or with ``sequence``, ``pattern`` with files, ``neighbours < 1``.
    """
    images = _as_list(images)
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
            jobs.append((p, [paths[j] for j in order]))  # nearest first: the baseline refers to the nearest
        return jobs
    if source is not None:
        if not (len(images) == 1 and Path(images[0]).is_dir()):
            raise ValueError("--source only applies to a folder; with files, the first file is the source")
        match = [p for p in paths if p.name == source or str(p) == source]
        if not match:
            raise ValueError(f"--source {source!r} is not an image of {str(images[0])!r} "
                             f"(images: {', '.join(p.name for p in paths[:10])}{' ...' if len(paths) > 10 else ''})")
        src = match[0]
        return [(src, [p for p in paths if p != src])]
    return [(paths[0], paths[1:])]


def folder_names(jobs: list[Job], out: str | os.PathLike | None = None) -> list[str]:
    """The output folder name of each job: the source's stem made safe, unique within the run.

    A stem becomes a name as target files do (:func:`fmnet.io.safe_stem`: only ``A-Za-z0-9._-``, no leading dot,
    so never ``.``, ``..``, empty or hidden); a name already taken (compared case-insensitively, for file systems
    that ignore case) is numbered ``_2``, ``_3``, ... with the first free number, so ``x.png``, ``x.jpg`` and
    ``x_2.png`` give ``x``, ``x_3`` and ``x_2``.

    Args:
        jobs: the jobs of :func:`make_jobs`.
        out: optional output folder: every ``out / name`` is checked, before any work, to resolve to a direct child
            of ``out`` and to be absent, empty or a complete earlier result (:func:`fmnet.io.is_result_folder`),
            the only folders :func:`fmnet.io.atomic_folder` replaces.

    Raises:
        ValueError: a name that would leave ``out`` (a symbolic link inside ``out``), or whose folder exists and
            is a file or not an fmd result.
    """
    stems = [safe_stem(src.name, "source") for src, _ in jobs]
    names: list[str] = [""] * len(stems)
    taken: set[str] = set()
    for k, stem in enumerate(stems):  # first pass: the first of each stem keeps it, unless another's number
        if stem.lower() not in taken:
            names[k] = stem
            taken.add(stem.lower())
    for k, stem in enumerate(stems):
        if names[k]:
            continue
        n = 2
        while f"{stem}_{n}".lower() in taken:
            n += 1
        names[k] = f"{stem}_{n}"
        taken.add(names[k].lower())
    if out is not None:
        root = Path(out).resolve()
        for name in names:
            where, dest = (root / name).resolve(), Path(out) / name
            if where.parent != root or dest.is_symlink():
                raise ValueError(f"output folder {str(dest)!r} resolves to {str(where)!r}, outside --out "
                                 f"{str(out)!r} (a symbolic link?); not writing there")
            if dest.exists() and not dest.is_dir():
                raise ValueError(f"output {str(dest)!r} exists and is not a folder; choose another --out")
            if dest.is_dir() and any(dest.iterdir()) and not is_result_folder(dest):
                raise ValueError(f"output folder {str(dest)!r} exists and is not an fmd result (no valid "
                                 f"{SUMMARY_NAME}); not replacing it: choose another --out")
    return names


class FrameCache:
    """Reads images (a small LRU cache), checks their sizes and resizes them to the network size.

    The first image checked fixes the network size (``size``, or about ``pixels`` pixels with its aspect, sides
    multiples of 32) and the size every other image must have (or, with ``size``, the aspect ratio within 1%).

    Args:
        size: the network size ``(W, H)``, or ``None`` for :func:`fmnet.io.default_size` of the first image.
        pixels: the pixel count of the default network size.
        capacity: images kept decoded.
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
        """Decode ``path`` and check it (size, readability) without keeping it.

        Raises:
            FileNotFoundError, ValueError: unreadable, too small, or a size that does not fit the first image's.
        """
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
        """The image at the network size, ``(h, w, 3)`` float32 in ``[0, 1]``."""
        return self._load(path)[0]

    def original(self, path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
        """The image as read, ``(H, W, 3)`` float32 in ``[0, 1]`` (resized to ``size = (W, H)`` if given)."""
        img = self._load(path)[1]
        return img if size is None else resize_image(img, size)
