"""Camera intrinsics from the command line, text files and COLMAP models.

Accepted forms (all give a 3x3 ``K`` in pixels of the image as it is on disk, pixel centres at integer
coordinates as in docs/conventions.md):

- a string ``fx,fy,cx,cy`` (commas or spaces);
- a text file holding 4 numbers (``fx fy cx cy``), a 3x3 matrix, or a 3x4 / 4x4 matrix whose top-left 3x3 block
  is ``K`` (ScanNet's ``intrinsic_*.txt``); ``#`` starts a comment;
- a COLMAP ``cameras.txt`` / ``cameras.bin`` or a COLMAP model folder, read through pycolmap. COLMAP puts pixel
  centres at half-integer coordinates, so ``cx = cx_colmap - 0.5`` and ``cy = cy_colmap - 0.5``. Lens distortion
  parameters are ignored (with a warning): undistort the images first for distorted cameras.
"""

from __future__ import annotations

import functools
import logging
import re
import shutil
import struct
import tempfile
from pathlib import Path

import numpy as np

from fmnet.io.textfile import MAX_INTRINSICS_BYTES, read_text_file

__all__ = ["intrinsics_from_values", "intrinsics_from_text", "intrinsics_from_colmap", "read_intrinsics",
           "colmap_image_cameras"]

log = logging.getLogger(__name__)

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_DISTORTION_FREE = {"SIMPLE_PINHOLE", "PINHOLE"}
_WARNED: set = set()  # (model path, camera id) whose distortion warning was given


def _check_k(K: np.ndarray, where: str) -> np.ndarray:
    if not np.isfinite(K).all():
        raise ValueError(f"intrinsics from {where} hold non-finite values")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"intrinsics from {where}: focal lengths must be positive, got fx={K[0, 0]:g}, "
                         f"fy={K[1, 1]:g}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise ValueError(f"intrinsics from {where}: not an upper-triangular camera matrix with last row "
                         f"(0, 0, 1): {K.tolist()}")
    return K


def intrinsics_from_values(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` as float64 ``(3, 3)``, checked.

    Raises:
        ValueError: non-finite values or non-positive focal lengths.
    """
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
    return _check_k(K, f"fx,fy,cx,cy = {fx:g},{fy:g},{cx:g},{cy:g}")


def intrinsics_from_text(text: str, where: str = "text") -> np.ndarray:
    """Parse 4 numbers (``fx fy cx cy``), a 3x3, 3x4 or 4x4 matrix (top-left 3x3 is ``K``) from text.

    Args:
        text: the numbers, separated by spaces, commas, semicolons, brackets or newlines; ``#`` comments.
        where: what the text is (a file name), for error messages.

    Returns:
        ``(3, 3)`` float64 ``K``.

    Raises:
        ValueError: anything other than 4, 9, 12 or 16 numbers, a stray word, or an invalid ``K``.
    """
    body = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    tokens = [tok for tok in re.split(r"[\s,;\[\]()]+", body) if tok]
    bad = [tok for tok in tokens if re.fullmatch(_NUMBER, tok) is None]
    if bad:
        raise ValueError(f"intrinsics {where}: {bad[0]!r} is not a number; expected 'fx fy cx cy', a 3x3 matrix "
                         "or a 4x4 matrix")
    values = np.array([float(tok) for tok in tokens], dtype=np.float64)
    if values.size == 4:
        return intrinsics_from_values(*values)
    if values.size == 9:
        K = values.reshape(3, 3)
    elif values.size in (12, 16):
        K = values.reshape(-1, 4)[:3, :3].copy()
    else:
        raise ValueError(f"intrinsics {where}: found {values.size} numbers; expected 4 ('fx fy cx cy'), 9 (3x3 K), "
                         "12 (3x4) or 16 (4x4)")
    return _check_k(K, where)


def _load_colmap_cameras(path: Path):
    """Cameras of a COLMAP model folder or of a lone cameras.txt / cameras.bin, through pycolmap (cached while the
    file is unchanged, so that a sequence of sources reads a large model once)."""
    if path.is_dir():
        for sub in (path, path / "sparse", path / "sparse" / "0", path / "0"):
            for ext in (".bin", ".txt"):
                if (sub / f"cameras{ext}").is_file():
                    return _load_colmap_cameras(sub / f"cameras{ext}")
        raise FileNotFoundError(f"COLMAP folder {str(path)!r} has no cameras.bin or cameras.txt "
                                "(looked in it, sparse/ and sparse/0/)")
    if not path.is_file():
        raise FileNotFoundError(f"COLMAP camera file {str(path)!r} does not exist")
    return _read_colmap_cameras(str(path.resolve()), path.stat().st_mtime_ns)


@functools.lru_cache(maxsize=4)
def _read_colmap_cameras(path_str: str, mtime_ns: int):
    import pycolmap

    path = Path(path_str)
    binary = path.suffix == ".bin"
    ext = ".bin" if binary else ".txt"
    folder = path.parent
    have_all = path.name == f"cameras{ext}" and all((folder / f"{n}{ext}").is_file() for n in ("images", "points3D"))
    rec = pycolmap.Reconstruction()
    with tempfile.TemporaryDirectory(prefix="fmd_colmap_") as tmp:
        if not have_all:  # a lone cameras file: give pycolmap empty image and point lists beside it
            shutil.copy(path, Path(tmp) / f"cameras{ext}")
            for n in ("images", "points3D"):
                with open(Path(tmp) / f"{n}{ext}", "wb") as f:
                    if binary:
                        f.write(struct.pack("<Q", 0))
            folder = Path(tmp)
        try:
            (rec.read_binary if binary else rec.read_text)(str(folder))
        except (ValueError, RuntimeError, IndexError, KeyError) as exc:
            where = str(folder if have_all else path)
            hint = ("; an image refers to a camera (or rig) the model does not define"
                    if isinstance(exc, (IndexError, KeyError)) else "")
            raise ValueError(f"COLMAP model at {where!r} could not be read: {' '.join(str(exc).split())}"
                             f"{hint}") from None
    if rec.num_cameras() == 0:
        raise ValueError(f"COLMAP camera file {str(path)!r} holds no camera")
    return rec


def intrinsics_from_colmap(path: str | Path, camera_id: int | None = None, image_name: str | None = None
                           ) -> tuple[np.ndarray, tuple[int, int]]:
    """``K`` and image size of a COLMAP camera.

    Args:
        path: a COLMAP model folder (or its parent holding ``sparse/0``), or a ``cameras.txt`` / ``cameras.bin``.
        camera_id: which camera; default: the camera of ``image_name`` if the model has that image, else the only
            camera.
        image_name: a file name (for example the source image's) to look up in the model's images.

    Returns:
        ``(K, (W, H))``: ``(3, 3)`` float64 in this project's pixel-centre convention and the size COLMAP's camera
        refers to.

    Raises:
        FileNotFoundError: nothing COLMAP at ``path``.
        ValueError: unreadable model, unknown ``camera_id``, or several cameras and no way to choose.
    """
    path = Path(path)
    rec = _load_colmap_cameras(path)
    cameras = rec.cameras
    if camera_id is None and image_name is not None and rec.num_images() > 0:
        match = rec.find_image_with_name(Path(image_name).name)
        if match is not None:
            camera_id = match.camera_id
    if camera_id is None:
        if len(cameras) != 1:
            raise ValueError(f"COLMAP model {str(path)!r} has {len(cameras)} cameras (ids {sorted(cameras.keys())}) "
                             f"and no image named {image_name!r}; cannot tell which camera to use")
        camera_id = next(iter(cameras.keys()))
    if camera_id not in cameras:
        raise ValueError(f"COLMAP model {str(path)!r} has no camera {camera_id} (ids {sorted(cameras.keys())})")
    cam = cameras[camera_id]
    if cam.model.name not in _DISTORTION_FREE and (str(path), camera_id) not in _WARNED:
        _WARNED.add((str(path), camera_id))
        log.warning("COLMAP camera %d is a %s model; its distortion parameters are ignored (undistort the images "
                    "first for exact geometry)", camera_id, cam.model.name)
    K = np.array(cam.calibration_matrix(), dtype=np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return _check_k(K, f"COLMAP camera {camera_id} of {str(path)!r}"), (int(cam.width), int(cam.height))


def colmap_image_cameras(path: str | Path, image_names) -> tuple[dict[str, int], int]:
    """The camera id of each named image a COLMAP model holds, and how many cameras the model's images use.

    Args:
        path: a COLMAP model folder (or its parent holding ``sparse/0``), or a ``cameras.txt`` / ``cameras.bin``
            (which holds no images: the result is then empty).
        image_names: file names to look up (by the model's name or its last path component).

    Returns:
        ``({name: camera_id} for the names found, number of distinct cameras of the model's images)``.
    """
    rec = _load_colmap_cameras(Path(path))
    by_name: dict[str, int] = {}
    for im in rec.images.values():
        by_name.setdefault(im.name, im.camera_id)
        by_name.setdefault(Path(im.name).name, im.camera_id)
    found = {n: by_name[Path(n).name] for n in image_names if Path(n).name in by_name}
    return found, len({im.camera_id for im in rec.images.values()})


def read_intrinsics(spec: str | Path, image_name: str | None = None) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Intrinsics from the ``--intrinsics`` argument: ``fx,fy,cx,cy`` values, a text file or COLMAP cameras.

    Args:
        spec: ``"fx,fy,cx,cy"`` (4 numbers), or a path to a text file / ``cameras.txt`` / ``cameras.bin`` / COLMAP
            model folder.
        image_name: for a COLMAP model with several cameras, the image whose camera is meant.

    Returns:
        ``(K, size)``: ``(3, 3)`` float64 and the ``(W, H)`` the camera refers to when the source says (COLMAP),
        else ``None`` (the image's own size is meant).

    Raises:
        FileNotFoundError: ``spec`` is neither 4 numbers nor an existing path.
        ValueError: the values or the file are malformed, or the file holds more than 4 MiB (``/dev/zero``).
    """
    text = str(spec).strip()
    tokens = [tok for tok in re.split(r"[\s,]+", text) if tok]
    path = Path(text)
    if not path.exists() and len(tokens) == 4 and all(re.fullmatch(_NUMBER, tok) for tok in tokens):
        return intrinsics_from_values(*(float(tok) for tok in tokens)), None
    if not path.exists():
        raise FileNotFoundError(f"intrinsics {text!r} is neither 'fx,fy,cx,cy' nor an existing file")
    if path.is_dir() or path.name in ("cameras.txt", "cameras.bin"):
        return intrinsics_from_colmap(path, image_name=image_name)
    if path.suffix == ".bin":
        raise ValueError(f"intrinsics file {text!r}: binary files must be COLMAP cameras.bin")
    content = read_text_file(path, MAX_INTRINSICS_BYTES, "intrinsics file")
    if content.lstrip().startswith("# Camera list"):  # a COLMAP cameras.txt under another name
        return intrinsics_from_colmap(path, image_name=image_name)
    return intrinsics_from_text(content, where=f"file {text!r}"), None
