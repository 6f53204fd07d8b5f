"""Any COLMAP reconstruction (read with pycolmap): registered images, their poses and pinhole K; no depth.

COLMAP's image poses are ``cam_from_world`` (world -> camera); they are inverted to camera-to-world. COLMAP puts
pixel centres at half-integers (the top-left corner is (0, 0)), so ``cx = cx_colmap - 0.5`` here. Only
undistorted pinhole models are exact; for models with distortion the distortion is ignored (logged once), so
undistort first (``colmap image_undistorter``) for accurate geometry. COLMAP's scale is arbitrary: translations
are in the reconstruction's units. Every image's camera must have the size of its file (a model of resized or
cropped images is refused, since its intrinsics would be silently wrong).
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import List, Optional, Union

import numpy as np

from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.readers import read_rgb
from fmnet.io.images import read_image_size
from fmnet.io.poses import check_colmap_camera_size

__all__ = ["ColmapDataset", "frames_from_colmap"]

logger = logging.getLogger(__name__)
_PINHOLE = {"SIMPLE_PINHOLE", "PINHOLE"}


def _find_model(path: Path) -> Path:
    for cand in (path, path / "sparse", path / "sparse" / "0", path / "0"):
        if any((cand / f"images.{ext}").is_file() for ext in ("bin", "txt")):
            return cand
    raise FileNotFoundError(f"no COLMAP model (images.bin/.txt, cameras.*, points3D.*) in {path} "
                            f"or its sparse/, sparse/0/ subfolders")


def frames_from_colmap(model: Union[str, Path], image_dir: Union[str, Path]) -> List[Frame]:
    """Frames of every registered image of a COLMAP model, sorted by image name.

    Args:
        model: folder with ``cameras``, ``images``, ``points3D`` (.bin or .txt).
        image_dir: folder the image names are relative to.

    Returns:
        Frames (no depth) with K in pixel-centre coordinates and camera-to-world poses.
    """
    import pycolmap

    model, image_dir = Path(model), Path(image_dir)
    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception as exc:  # pycolmap raises its own error types
        raise ValueError(f"{model}: cannot read the COLMAP reconstruction ({exc})") from None
    frames = []
    warned = False
    for image_id in sorted(rec.images, key=lambda i: rec.images[i].name):
        im = rec.images[image_id]
        if hasattr(im, "has_pose") and not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        if cam.model_name not in _PINHOLE and not warned:
            logger.warning("%s: camera model %s has distortion, which is ignored (undistort the images first)",
                           model, cam.model_name)
            warned = True
        K = np.asarray(cam.calibration_matrix(), np.float64).copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        w2c = np.eye(4)
        w2c[:3, :4] = np.asarray(cfw.matrix(), np.float64)
        c2w = np.linalg.inv(w2c)
        path = image_dir / im.name
        if not path.is_file():
            raise FileNotFoundError(f"{model}: image {im.name} of the reconstruction is not in {image_dir}")
        check_colmap_camera_size(cam, read_image_size(path), im.name, str(model))
        frames.append(Frame(Path(im.name).stem, functools.partial(read_rgb, str(path)), K, c2w))
    if not frames:
        raise ValueError(f"{model}: the reconstruction has no registered images")
    return frames


class ColmapDataset(PosedFramesDataset):
    """Samples from a COLMAP reconstruction (poses and K, no depth, no flow).

    Args:
        path: the model folder (or a project folder with ``sparse/0``).
        image_dir: folder of the images (default: ``path/images``, ``path/../images`` or ``path/../../images``).
        num_views: views per sample, the source included.
        size: output ``(W, H)``.
        **kw: grouping and other options of :class:`PosedFramesDataset` (default ``grouping="gap"`` over the
            images sorted by name; ``grouping="baseline"`` with ``min_baseline``/``max_baseline`` in model units).
    """

    def __init__(self, path: Union[str, Path], image_dir: Optional[Union[str, Path]] = None, num_views: int = 2,
                 size=(320, 256), **kw):
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"COLMAP folder not found: {root}")
        model = _find_model(root)
        if image_dir is None:
            cands = [root / "images", model.parent / "images", model.parent.parent / "images",
                     model.parent.parent.parent / "images"]
            image_dir = next((c for c in cands if c.is_dir()), None)
            if image_dir is None:
                raise FileNotFoundError(f"no images/ folder next to {model}; pass image_dir=")
        frames = frames_from_colmap(model, image_dir)
        super().__init__({root.name: frames}, num_views=num_views, size=size, **kw)
