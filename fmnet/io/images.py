"""Reading the user's images: decoding, conversion to RGB float, size checks and resizing.

Every image leaves this module as a ``(H, W, 3)`` float32 RGB array in ``[0, 1]``:

- 8-bit images are divided by 255, 16-bit images by 65535 (logged);
- grayscale images are repeated to three channels (logged);
- RGBA / grayscale-alpha images lose their alpha channel (a warning: transparent pixels keep their colour);
- floating-point images (TIFF/EXR) must already be in ``[0, 1]``.
"""

from __future__ import annotations

import fnmatch
import logging
import re
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from fmnet.padding import default_size

__all__ = [
    "IMAGE_EXTENSIONS",
    "MAX_IMAGE_PIXELS",
    "MAX_IMAGE_BYTES",
    "check_image_file",
    "list_images",
    "read_image",
    "decode_image",
    "rgb_from_decoded",
    "read_image_size",
    "read_images",
    "resize_image",
    "default_size",
    "parse_size",
    "tensor_from_image",
    "image_from_tensor",
    "write_image",
]

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pnm")
MAX_IMAGE_PIXELS = 100_000_000  # an image declaring more pixels (100 megapixels) is refused before it is decoded
MAX_IMAGE_BYTES = 2**30  # an image file larger than 1 GiB is refused before it is read


def _natural_key(path: Path) -> list:
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", path.name)]


def list_images(folder: str | Path, pattern: str | None = None) -> list[Path]:
    """The image files of a folder (not recursive), in natural order (``img2`` before ``img10``).

    Args:
        folder: a directory.
        pattern: optional glob on the file names (``"*.color.jpg"``) to pick some images of a mixed folder.

    Returns:
        The paths whose suffix is one of :data:`IMAGE_EXTENSIONS` (case-insensitive) and that match ``pattern``.

    Raises:
        FileNotFoundError: ``folder`` does not exist or is not a directory.
        ValueError: ``folder`` holds no (matching) image file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder {str(folder)!r} does not exist or is not a directory")
    paths = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
                    and (pattern is None or fnmatch.fnmatch(p.name, pattern))), key=_natural_key)
    if not paths:
        what = f"matching {pattern!r}" if pattern is not None else f"(looked for {', '.join(IMAGE_EXTENSIONS)})"
        raise ValueError(f"image folder {str(folder)!r} holds no image file {what}")
    return paths


_NOTED: set[tuple[str, str]] = set()  # (what was converted, the folder part of the name): logged once at INFO


def _note(kind: str, what: str, message: str) -> None:
    """Log a conversion at INFO the first time per kind and folder (``what`` up to its last path separator),
    at DEBUG after that: a folder of grayscale frames says so once, not once per frame."""
    key = (kind, re.sub(r"[^/\\]*$", "", what))
    if key in _NOTED:
        log.debug(message, what)
        return
    _NOTED.add(key)
    log.info(message + " (further such images in that folder: at DEBUG level)", what)


def rgb_from_decoded(img: np.ndarray | None, what: str) -> np.ndarray:
    """An OpenCV-decoded image (BGR / BGRA / gray, 8 or 16 bit or float) as RGB float32 ``(H, W, 3)`` in [0, 1].

    The one set of rules for every image fmd reads (files, and encoded bytes inside datasets): 8-bit / 255,
    16-bit / 65535, float must be finite and in [0, 1], gray repeated to 3 channels, alpha dropped.

    Raises:
        ValueError: ``img`` is None (not decodable), or breaks a rule above; the message names ``what``.
    """
    if img is None:
        raise ValueError(f"{what} is not a readable image (OpenCV could not decode it)")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.dtype == np.uint8:
        out = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        _note("16-bit", what, "%s: 16-bit image, scaled by 1/65535")
        out = img.astype(np.float32) / 65535.0
    elif img.dtype in (np.float32, np.float64):
        out = img.astype(np.float32)
        if not np.isfinite(out).all():
            raise ValueError(f"{what} holds non-finite values")
        if out.min() < 0.0 or out.max() > 1.0:
            raise ValueError(f"{what} is floating point with values in [{out.min():g}, {out.max():g}]; "
                             "expected [0, 1]")
    else:
        raise ValueError(f"{what} has unsupported pixel type {img.dtype}")
    if out.ndim == 2:
        _note("grayscale", what, "%s: grayscale image, repeated to 3 channels")
        return np.repeat(out[..., None], 3, axis=2)
    channels = out.shape[2]
    if channels == 2:  # grayscale + alpha
        log.warning("%s: grayscale image with an alpha channel; alpha dropped", what)
        return np.repeat(out[..., :1], 3, axis=2)
    if channels == 4:
        log.warning("%s: RGBA image; alpha channel dropped (transparent pixels keep their colour)", what)
        out = out[..., :3]
    elif channels != 3:
        raise ValueError(f"{what} has {channels} channels; expected 1 (gray), 3 (RGB) or 4 (RGBA)")
    return np.ascontiguousarray(out[..., ::-1])  # OpenCV decodes BGR


def decode_image(data: bytes | np.ndarray, what: str = "image") -> np.ndarray:
    """Encoded image bytes (PNG, JPEG, WebP, ...) -> RGB float32 ``(H, W, 3)`` in [0, 1] (:func:`rgb_from_decoded`)."""
    buf = np.frombuffer(bytes(data) if not isinstance(data, np.ndarray) else data.tobytes(), np.uint8)
    if buf.size > MAX_IMAGE_BYTES:
        raise ValueError(f"{what}: {buf.size:,} bytes of encoded image, more than the {MAX_IMAGE_BYTES:,} fmd reads")
    import io

    size = _declared_size(io.BytesIO(buf.tobytes()))
    if size is not None and size[0] * size[1] > MAX_IMAGE_PIXELS:
        raise ValueError(f"{what}: the image declares {size[0]}x{size[1]} pixels, more than the "
                         f"{MAX_IMAGE_PIXELS / 1e6:.0f} megapixels fmd decodes")
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise ValueError(f"{what}: cannot decode the image bytes ({buf.size} bytes)")
    return rgb_from_decoded(img, what)


def _declared_size(path) -> tuple[int, int] | None:
    """``(W, H)`` from the file's header (PIL reads only the header), or None when PIL does not know the format."""
    from PIL import Image, UnidentifiedImageError

    limit = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # PIL's own bomb check would hide the size; fmd's limit is checked by the caller
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = limit


def check_image_file(path: str | Path) -> tuple[int, int] | None:
    """Refuse an image file too large to read safely, before reading or decoding it.

    Args:
        path: an image file.

    Returns:
        ``(W, H)`` as its header declares it, or None for a format PIL does not read (OpenCV decodes it then,
        under its own pixel limit).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: not a regular file, more than :data:`MAX_IMAGE_BYTES` (1 GiB) on disk, or a header
            declaring more than :data:`MAX_IMAGE_PIXELS` (100 megapixels); the message names the file and size.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"image {str(path)!r} does not exist")
    if not path.is_file():
        raise ValueError(f"image {str(path)!r} is not a regular file")
    nbytes = path.stat().st_size
    if nbytes > MAX_IMAGE_BYTES:
        raise ValueError(f"image {str(path)!r} is {nbytes:,} bytes on disk, more than the {MAX_IMAGE_BYTES:,} "
                         f"bytes ({MAX_IMAGE_BYTES / 2**30:.0f} GiB) fmd reads; not an image it can use")
    size = _declared_size(path)
    if size is not None and size[0] * size[1] > MAX_IMAGE_PIXELS:
        raise ValueError(f"image {str(path)!r} declares {size[0]}x{size[1]} pixels "
                         f"({size[0] * size[1] / 1e6:.0f} megapixels), more than the "
                         f"{MAX_IMAGE_PIXELS / 1e6:.0f} megapixels fmd decodes; resize it first")
    return size


def read_image(path: str | Path) -> np.ndarray:
    """Decode one image file into RGB float32 in ``[0, 1]``.

    Args:
        path: an image file readable by OpenCV (PNG, JPEG, BMP, TIFF, WebP, PNM).

    Returns:
        ``(H, W, 3)`` float32 RGB array in ``[0, 1]``.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file cannot be decoded as an image, or holds values outside ``[0, 1]`` / non-finite
            values (floating-point images), or has an unsupported channel count, or is too large
            (:func:`check_image_file`: over 1 GiB, or declaring over 100 megapixels; checked before reading).
    """
    path = Path(path)
    check_image_file(path)
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ValueError(f"image {str(path)!r} is not a readable image file (OpenCV could not decode it)")
    return rgb_from_decoded(img, f"image {str(path)!r}")


def read_image_size(path: str | Path) -> tuple[int, int]:
    """``(W, H)`` of an image file from its header (PIL; falls back to decoding with OpenCV).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: not a readable image.
    """
    size = check_image_file(path)
    if size is not None:
        return size
    img = read_image(path)
    return img.shape[1], img.shape[0]


def parse_size(text: str) -> tuple[int, int]:
    """Parse a ``WxH`` string such as ``320x256`` into ``(W, H)``.

    Raises:
        ValueError: not two positive integers separated by ``x``.
    """
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if match is None or int(match.group(1)) <= 0 or int(match.group(2)) <= 0:
        raise ValueError(f"size {text!r} is not WxH with positive integers (for example 320x256)")
    return int(match.group(1)), int(match.group(2))


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an ``(H, W, C)`` image to ``size = (W, H)``: area averaging when shrinking, bilinear otherwise.

    The matching intrinsics are ``fmgeo.scale_intrinsics(K, W'/W, H'/H)``.
    """
    w, h = size
    if img.shape[1] == w and img.shape[0] == h:
        return img
    shrink = w < img.shape[1] and h < img.shape[0]
    out = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    if out.ndim == 2:
        out = out[..., None]
    return np.clip(out, 0.0, 1.0) if out.dtype.kind == "f" else out


def read_images(paths: Sequence[str | Path], size: tuple[int, int] | None = None
                ) -> tuple[np.ndarray, tuple[int, int]]:
    """Read views of one scene and bring them to one size.

    All images must have the same size. With ``size`` given, images of different sizes are accepted when their
    aspect ratios agree (within 1%), and every image is resized to ``size``; otherwise differing sizes are
    refused, naming the files and their sizes.

    Args:
        paths: the image files (source first, by convention).
        size: ``(W, H)`` to resize to, or ``None`` to keep the common size.

    Returns:
        ``(images, original_size)``: ``(V, H, W, 3)`` float32 RGB in ``[0, 1]`` and the ``(W, H)`` of the first
        image as read from disk (the size its intrinsics refer to).

    Raises:
        FileNotFoundError: an image does not exist.
        ValueError: an image cannot be read, or the sizes differ (see above), or ``paths`` is empty.
    """
    if len(paths) == 0:
        raise ValueError("paths is empty: give at least one image")
    imgs = [read_image(p) for p in paths]
    sizes = [(im.shape[1], im.shape[0]) for im in imgs]
    if len(set(sizes)) > 1:
        listing = ", ".join(f"{Path(p).name} {w}x{h}" for p, (w, h) in zip(paths, sizes))
        if size is None:
            raise ValueError(f"images have different sizes ({listing}); give --size WxH to resize them all "
                             "(only possible when their aspect ratios agree)")
        aspects = [w / h for w, h in sizes]
        if max(aspects) / min(aspects) > 1.01:
            raise ValueError(f"images have different sizes and aspect ratios ({listing}); resizing would "
                             "distort them differently, so they cannot share one camera")
    if size is not None:
        imgs = [resize_image(im, size) for im in imgs]
    return np.stack(imgs).astype(np.float32), sizes[0]


def tensor_from_image(img: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` or ``(V, H, W, 3)`` array -> ``(3, H, W)`` or ``(V, 3, H, W)`` float32 tensor."""
    t = torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32))
    return t.movedim(-1, -3).contiguous()


def image_from_tensor(t: torch.Tensor) -> np.ndarray:
    """``(3, H, W)`` float tensor in ``[0, 1]`` -> ``(H, W, 3)`` uint8 RGB array."""
    if t.ndim != 3 or t.shape[0] != 3:
        raise ValueError(f"image must be (3, H, W), got shape {tuple(t.shape)}")
    arr = t.detach().to("cpu", torch.float32).clamp(0, 1).movedim(0, -1).numpy()
    return (arr * 255.0 + 0.5).astype(np.uint8)


def write_image(path: str | Path, img: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` RGB image (uint8, or float in ``[0, 1]``) as PNG/JPEG by the suffix of ``path``."""
    path = Path(path)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"img must be (H, W, 3) RGB, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(path.suffix or ".png", np.ascontiguousarray(img[..., ::-1]))
    if not ok:
        raise ValueError(f"could not encode image {str(path)!r}")
    buf.tofile(str(path))
    return path
