"""The camera of the pipeline: intrinsics from numbers, a file or a COLMAP model, and their plausibility.

``K`` is ``(3, 3)`` float64 in pixels of the images as they are on disk, pixel centres at integer coordinates
(docs/conventions.md); all views share it.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fmnet.io import intrinsics_from_colmap, intrinsics_from_text, intrinsics_from_values, read_intrinsics
from fmnet.io.intrinsics import colmap_image_cameras

__all__ = ["camera_from_spec", "check_camera", "check_camera_plausible", "check_one_camera"]

log = logging.getLogger("fmnet.pipeline")


def _colmap_path(intrinsics, colmap) -> str | os.PathLike | None:
    """The COLMAP model or cameras file the camera comes from, or None (numbers, a text file)."""
    if intrinsics is None:
        return colmap
    if isinstance(intrinsics, (str, os.PathLike)):
        p = Path(str(intrinsics).strip())
        if p.is_dir() or p.name in ("cameras.txt", "cameras.bin"):
            return p
    return None


def check_one_camera(model: str | os.PathLike, image_names: Sequence[str] | None, source_name: str | None,
                     K: np.ndarray, size: tuple[int, int] | None) -> None:
    """Refuse images of a run that a COLMAP model gives other intrinsics than the source's camera.

    fmd uses one camera for every view of a source (``FMD.predict`` takes one ``K``), the camera of the source image
    (:func:`camera_from_spec`). A model whose images use several cameras is fine as long as the images of the run
    share the source's intrinsics; otherwise the targets would silently be read with the source's ``K``.

    Args:
        model: the COLMAP model folder (or cameras file).
        image_names: every image of the run (sources and targets); None = not known: a model whose images use
            several cameras is then only warned about.
        source_name: the image whose camera is ``K``.
        K: ``(3, 3)`` its intrinsics; ``size``: ``(W, H)`` of its camera.

    Raises:
        ValueError: naming an image whose camera differs from the source's, both cameras and what to do.
    """
    names = list(image_names or [])
    found, n_cameras = colmap_image_cameras(model, names)
    if image_names is None:
        if n_cameras > 1:
            log.warning("COLMAP model %s: its images use %d cameras; fmd uses the camera of %s for every view, so "
                        "images of another camera are read with the wrong intrinsics", str(model), n_cameras,
                        source_name)
        return
    for name in names:
        if name not in found:
            continue
        K_i, size_i = intrinsics_from_colmap(model, camera_id=found[name])
        if (size is not None and tuple(size_i) != tuple(size)) or \
                not np.allclose(K_i, K, rtol=1e-6, atol=1e-6 * max(1.0, float(np.abs(K).max()))):
            raise ValueError(
                f"COLMAP model {str(model)!r}: {name} uses camera {found[name]} (fx={K_i[0, 0]:.6g}, "
                f"fy={K_i[1, 1]:.6g}, cx={K_i[0, 2]:.6g}, cy={K_i[1, 2]:.6g}, {size_i[0]}x{size_i[1]}) but the source "
                f"{source_name} uses other intrinsics (fx={K[0, 0]:.6g}, fy={K[1, 1]:.6g}, cx={K[0, 2]:.6g}, "
                f"cy={K[1, 2]:.6g}): fmd reads every view of a source with one camera, so these images cannot be "
                "processed together; run each camera's images separately, or undistort/resize them to one camera")


def camera_from_spec(intrinsics=None, colmap: str | os.PathLike | None = None,
                     image_name: str | None = None, image_names: Sequence[str] | None = None
                     ) -> tuple[np.ndarray, tuple[int, int] | None]:
    """``(K, size)`` from :attr:`PipelineOptions.intrinsics` or :attr:`PipelineOptions.colmap`.

    Args:
        intrinsics: ``"fx,fy,cx,cy"``, a file (see :func:`fmnet.io.read_intrinsics`), 4 numbers or a ``(3, 3)``
            array.
        colmap: a COLMAP model folder (used when ``intrinsics`` is None).
        image_name: the image whose COLMAP camera is meant (the source's file name).
        image_names: every image of the run: with a COLMAP model, each must have the source's intrinsics
            (:func:`check_one_camera`); None = not checked (a model with several cameras is warned about).

    Returns:
        ``K (3, 3)`` float64 and the ``(W, H)`` a COLMAP camera refers to (else ``None``).

    Raises:
        ValueError: neither given, malformed values or files, images of the run with another COLMAP camera.
        FileNotFoundError: a file or model that does not exist.
    """
    if intrinsics is None and colmap is None:
        raise ValueError("no camera: give --intrinsics fx,fy,cx,cy (or a file) or --colmap DIR")
    model = _colmap_path(intrinsics, colmap)
    if model is not None:
        K, size = intrinsics_from_colmap(model, image_name=image_name)
        check_one_camera(model, image_names, image_name, K, size)
        return K, size
    if isinstance(intrinsics, (str, os.PathLike)):
        return read_intrinsics(intrinsics, image_name=image_name)
    a = np.asarray(intrinsics, dtype=np.float64)
    if a.shape == (4,):
        return intrinsics_from_values(*a.tolist()), None
    if a.shape == (3, 3):
        return intrinsics_from_text(" ".join(repr(float(x)) for x in a.ravel()), where="the given matrix"), None
    raise ValueError(f"intrinsics must be 'fx,fy,cx,cy', a file, 4 numbers or a 3x3 matrix, got shape {a.shape}")


def check_camera(K: np.ndarray, camera_size: tuple[int, int] | None, image_size: tuple[int, int],
                 image_name: str, where: str) -> np.ndarray:
    """Refuse a COLMAP camera of another size than the images, then :func:`check_camera_plausible`.

    Args:
        K: ``(3, 3)`` intrinsics; ``camera_size``: the ``(W, H)`` a COLMAP camera refers to, or None.
        image_size: ``(W, H)`` of the first image; ``image_name``: its name; ``where``: the camera's source.

    Returns:
        ``K`` unchanged.

    Raises:
        ValueError: a camera size that is not the image's, implausible intrinsics.
    """
    if camera_size is not None and tuple(camera_size) != tuple(image_size):
        raise ValueError(f"the COLMAP camera is {camera_size[0]}x{camera_size[1]} but {image_name} is "
                         f"{image_size[0]}x{image_size[1]}: the model describes images of another size (resized or "
                         "cropped), so its intrinsics do not apply to these files")
    check_camera_plausible(K, image_size, where=where)
    return K


def check_camera_plausible(K: np.ndarray, size: tuple[int, int], where: str = "intrinsics") -> list[str]:
    """Refuse intrinsics no real camera has for an image of ``size = (W, H)``; warn on unusual ones.

    Refused: a principal point more than one image size outside the image, or a field of view above 175 or
    below 0.1 degrees. Warned (logged and returned): a principal point outside the image, a field of view above
    150 or below 2 degrees, ``fx / fy`` outside ``[1/1.5, 1.5]``.

    Args:
        K: ``(3, 3)`` intrinsics in pixels of the image.
        size: ``(W, H)`` of the image.
        where: where ``K`` came from, for the messages.

    Returns:
        The warnings, as sentences.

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
