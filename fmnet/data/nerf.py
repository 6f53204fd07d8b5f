"""NeRF / instant-ngp captures: ``transforms.json`` (or ``transforms_<split>.json``) with camera-to-world poses in
OpenGL camera axes, pinhole intrinsics and optional OpenCV radial-tangential distortion; no depth.

What is read (the keys of instant-ngp's loader and of the original NeRF Blender sets):

- Intrinsics from the top level, overridden per frame where a frame has the key (instant-ngp allows it):
  focal length ``fl_x`` / ``fl_y`` (pixels), else ``camera_angle_x`` / ``camera_angle_y`` (full field of view in
  radians, ``f = 0.5 w / tan(angle / 2)``), else ``x_fov`` / ``y_fov`` (degrees); with one axis only, both focal
  lengths are equal. ``cx`` / ``cy`` default to the image centre; ``w`` / ``h`` default to the image file's size
  (and must equal it when given). instant-ngp, and COLMAP from which ``colmap2nerf.py`` copies them, put the
  top-left pixel's *corner* at (0, 0), so ``cx = cx_json - 0.5`` here (pixel centres at integer coordinates,
  docs/conventions.md); the default centre is ``(w - 1) / 2``.
- Distortion ``k1, k2, p1, p2`` (and ``k3``): OpenCV's radial-tangential model. With ``undistort=True`` (the
  default) every image is undistorted by OpenCV with the *same* K (``cv2.initUndistortRectifyMap`` with
  ``newCameraMatrix = K``, as ``cv2.undistort`` does): K is unchanged, the image keeps its size, and pixels whose
  source falls outside the distorted image are black. Fisheye / equirectangular / f-theta models are refused.
- ``frames[i].transform_matrix``: 4x4 **camera-to-world** with OpenGL camera axes (x right, y up, z backwards:
  the camera looks along -z); converted to OpenCV axes (x right, y down, z forward) as
  ``T_cv = T_gl @ diag(1, -1, -1, 1)`` (:func:`cam2world_from_nerf`). The scale is the capture's own (arbitrary).
- ``frames[i].file_path``: relative to the json's folder (or absolute), with or without extension (Blender sets:
  ``"./train/r_0"`` is ``train/r_0.png``). Entries whose image is missing are skipped (one warning with the
  count; instant-ngp's fox sample lists 17 removed images). RGBA images are composited on white (the NeRF
  convention for the Blender sets) or black (``background="black"``).

Frames are ordered by file name (natural sort: ``r_2`` before ``r_10``), not by their order in the json.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import re
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import cv2
import numpy as np

from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.readers import check_pose_matrix
from fmnet.io.images import IMAGE_EXTENSIONS, check_image_file, read_image_size, rgb_from_decoded

__all__ = ["NerfDataset", "NERF_TO_OPENCV", "cam2world_from_nerf", "nerf_camera", "read_nerf_image",
           "find_transforms", "frames_from_nerf"]

logger = logging.getLogger(__name__)

NERF_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplied onto an OpenGL/NeRF camera-to-world pose, it gives the OpenCV-axes camera-to-world pose."""

# camera_model values with a pinhole projection (+ optional radial-tangential distortion); instant-ngp writes none,
# nerfstudio writes OPENCV / OPENCV_FISHEYE / EQUIRECTANGULAR, COLMAP's names appear in converted sets
_PINHOLE_MODELS = {"PINHOLE", "SIMPLE_PINHOLE", "PERSPECTIVE", "OPENCV", "SIMPLE_RADIAL", "RADIAL"}
_INTRINSIC_KEYS = ("fl_x", "fl_y", "camera_angle_x", "camera_angle_y", "x_fov", "y_fov", "cx", "cy", "w", "h",
                   "k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2", "camera_model", "is_fisheye", "ftheta_p0",
                   "latlong")
_FOCAL_KEYS = ("fl_x", "fl_y", "camera_angle_x", "camera_angle_y", "x_fov", "y_fov")


def _natural_key(text: str) -> List[Any]:
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", text)]


def cam2world_from_nerf(transform_matrix: Any, what: str = "transform_matrix") -> np.ndarray:
    """OpenCV-axes camera-to-world pose from a NeRF ``transform_matrix`` (OpenGL camera axes).

    Args:
        transform_matrix: (4, 4) or (3, 4) camera-to-world, camera x right, y up, z backwards.
        what: name used in error messages (file and frame).

    Returns:
        (4, 4) float64 camera-to-world with camera x right, y down, z forward: ``T @ diag(1, -1, -1, 1)``, its
        rotation snapped to the nearest rotation (:func:`fmnet.data.readers.check_pose_matrix`).

    Raises:
        ValueError: not a 4x4 / 3x4 numeric matrix, non-finite values, a singular rotation block, or not rigid.
    """
    try:
        T = np.asarray(transform_matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: transform_matrix is not a numeric matrix") from None
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4):
        raise ValueError(f"{what}: transform_matrix must be 4x4 (or 3x4), got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{what}: transform_matrix has non-finite values")
    det = float(np.linalg.det(T[:3, :3]))
    if abs(det) < 1e-9:
        raise ValueError(f"{what}: transform_matrix is not invertible (det of its 3x3 block = {det:.3g})")
    return check_pose_matrix(T @ NERF_TO_OPENCV, what)


def _number(d: Dict[str, Any], key: str, what: str) -> float:
    try:
        v = float(d[key])
    except (TypeError, ValueError):
        raise ValueError(f"{what}: {key} must be a number, got {d[key]!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{what}: {key} is not finite ({v})")
    return v


def _focal(d: Dict[str, Any], w: int, h: int, what: str) -> Optional[Tuple[float, float]]:
    """instant-ngp's rule for one level (top or frame): per axis fl_*, else camera_angle_* (rad), else *_fov (deg);
    one axis given -> both equal; none -> None."""

    def axis(name: str, res: int) -> Optional[float]:
        if f"fl_{name}" in d:
            return _number(d, f"fl_{name}", what)
        for key, scale in ((f"camera_angle_{name}", 1.0), (f"{name}_fov", math.pi / 180.0)):
            if key in d:
                angle = _number(d, key, what) * scale
                if not 0.0 < angle < math.pi:
                    raise ValueError(f"{what}: {key} = {d[key]} is not a field of view in (0, 180) degrees")
                return 0.5 * res / math.tan(0.5 * angle)
        return None

    fx, fy = axis("x", w), axis("y", h)
    if fx is None and fy is None:
        return None
    fx = fx if fx is not None else fy
    fy = fy if fy is not None else fx
    assert fx is not None and fy is not None
    return fx, fy


def nerf_camera(meta: Dict[str, Any], frame: Dict[str, Any], image_size: Optional[Tuple[int, int]],
                what: str) -> Tuple[np.ndarray, np.ndarray, Tuple[int, int]]:
    """Intrinsics and distortion of one frame from the top-level keys and the frame's own (which win).

    Args:
        meta: the json's top level.
        frame: the frame's entry.
        image_size: ``(W, H)`` of the image file, or None if unknown (then ``w`` / ``h`` must be given).
        what: name used in error messages.

    Returns:
        K (3, 3) float64 with pixel centres at integer coordinates (``cx = cx_json - 0.5``), distortion
        ``(k1, k2, p1, p2, k3)`` float64 (OpenCV's order), and ``(W, H)``.

    Raises:
        ValueError: no focal length, non-numeric or non-finite values, a non-pinhole camera model, a size that
            differs from the image's, non-positive focal lengths.
    """
    cam = {k: meta[k] for k in _INTRINSIC_KEYS if k in meta}
    cam.update({k: frame[k] for k in _INTRINSIC_KEYS if k in frame})
    model = cam.get("camera_model")
    if model is not None and str(model).upper() not in _PINHOLE_MODELS:
        raise ValueError(f"{what}: unsupported camera_model {model!r}; only pinhole models with OpenCV "
                         f"radial-tangential distortion are read ({', '.join(sorted(_PINHOLE_MODELS))})")
    if cam.get("is_fisheye") or "ftheta_p0" in cam or cam.get("latlong"):
        kind = "fisheye" if cam.get("is_fisheye") else ("f-theta" if "ftheta_p0" in cam else "latlong")
        raise ValueError(f"{what}: unsupported {kind} camera; only pinhole models with OpenCV radial-tangential "
                         f"distortion are read")
    for key in ("k4", "k5", "k6"):
        if key in cam and _number(cam, key, what) != 0.0:
            raise ValueError(f"{what}: {key} = {cam[key]} is not part of the radial-tangential model read here "
                             f"(k1, k2, k3, p1, p2); fisheye and rational models are unsupported")
    if "w" in cam or "h" in cam:
        if "w" not in cam or "h" not in cam:
            raise ValueError(f"{what}: only one of w / h is given")
        wf, hf = _number(cam, "w", what), _number(cam, "h", what)
        if wf != int(wf) or hf != int(hf) or wf < 1 or hf < 1:
            raise ValueError(f"{what}: w / h must be positive whole numbers, got {cam['w']} / {cam['h']}")
        w, h = int(wf), int(hf)
        if image_size is not None and (w, h) != tuple(image_size):
            raise ValueError(f"{what}: the json says w x h = {w}x{h} but the image is {image_size[0]}x"
                             f"{image_size[1]}; its intrinsics would not fit (resized images need their own json)")
    elif image_size is None:
        raise ValueError(f"{what}: no w / h keys and no image to read the size from")
    else:
        w, h = int(image_size[0]), int(image_size[1])
    fl = _focal(frame, w, h, what) if any(k in frame for k in _FOCAL_KEYS) else None
    if fl is None:
        fl = _focal(meta, w, h, what)
    if fl is None:
        raise ValueError(f"{what}: missing intrinsics: no focal length (fl_x / fl_y, camera_angle_x / "
                         f"camera_angle_y or x_fov / y_fov) at the top level or in the frame")
    fx, fy = fl
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{what}: focal lengths must be positive, got fl_x = {fx}, fl_y = {fy}")
    cx = _number(cam, "cx", what) - 0.5 if "cx" in cam else (w - 1) / 2.0
    cy = _number(cam, "cy", what) - 0.5 if "cy" in cam else (h - 1) / 2.0
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    dist = np.array([_number(cam, k, what) if k in cam else 0.0 for k in ("k1", "k2", "p1", "p2", "k3")])
    return K, dist, (w, h)


@functools.lru_cache(maxsize=4)
def _undistort_maps(K: Tuple[float, ...], dist: Tuple[float, ...], size: Tuple[int, int]
                    ) -> Tuple[np.ndarray, np.ndarray]:
    Km = np.array(K, np.float64).reshape(3, 3)
    return cv2.initUndistortRectifyMap(Km, np.array(dist, np.float64), None, Km, size, cv2.CV_32FC1)


def read_nerf_image(path: str, background: str = "white", K: Optional[np.ndarray] = None,
                    dist: Optional[np.ndarray] = None) -> np.ndarray:
    """Read one NeRF image: alpha composited on a background, optionally undistorted.

    Args:
        path: the image file.
        background: ``white`` or ``black``: the colour transparent pixels of RGBA images get
            (``rgb * a + bg * (1 - a)``, straight alpha).
        K: (3, 3) intrinsics (pixel centres at integer coordinates), needed with ``dist``.
        dist: ``(k1, k2, p1, p2, k3)``; when given and not all zero, the image is undistorted with the same K
            (bilinear, black outside the distorted image).

    Returns:
        (H, W, 3) RGB float32 in [0, 1].

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: not a readable image, or a bad ``background``.
    """
    if background not in ("white", "black"):
        raise ValueError(f"background must be 'white' or 'black', got {background!r}")
    check_image_file(path)
    data = np.fromfile(str(path), dtype=np.uint8)
    raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    what = f"image {str(path)!r}"
    if raw is not None and raw.ndim == 3 and raw.shape[2] in (2, 4):
        scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(raw.dtype, 1.0)
        alpha = np.clip(raw[..., -1:].astype(np.float32) / scale, 0.0, 1.0)
        rgb = rgb_from_decoded(np.ascontiguousarray(raw[..., :-1]), what)
        bg = 1.0 if background == "white" else 0.0
        image = (rgb * alpha + bg * (1.0 - alpha)).astype(np.float32)
    else:
        image = rgb_from_decoded(raw, what)
    if dist is not None and np.any(np.asarray(dist) != 0):
        if K is None:
            raise ValueError(f"{what}: undistortion needs K")
        h, w = image.shape[:2]
        mx, my = _undistort_maps(tuple(np.asarray(K, np.float64).ravel().tolist()),
                                 tuple(np.asarray(dist, np.float64).ravel().tolist()), (w, h))
        image = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.ascontiguousarray(image, dtype=np.float32)


def find_transforms(path: Union[str, Path], split: Optional[str] = None) -> Path:
    """The json to read: ``path`` itself if it is a file, else ``transforms_<split>.json`` in the folder (when
    ``split`` is given and the folder has split files), else ``transforms.json``.

    Raises:
        FileNotFoundError: no such folder / file, or the requested split file is missing.
        ValueError: ``split`` given with a json file, or a malformed ``split``.
    """
    p = Path(path)
    if split is not None and not re.fullmatch(r"[A-Za-z0-9_-]+", str(split)):
        raise ValueError(f"split must be a name such as 'train', 'val' or 'test', got {split!r}")
    if p.is_file():
        if split is not None:
            raise ValueError(f"split={split!r} picks transforms_{split}.json in a folder; {p} is already a file "
                             f"(pass its folder, or no split)")
        return p
    if not p.is_dir():
        raise FileNotFoundError(f"NeRF transforms file or folder not found: {p}")
    splits = sorted(q.name[len("transforms_"):-len(".json")] for q in p.glob("transforms_*.json"))
    single = p / "transforms.json"
    if split is not None:
        cand = p / f"transforms_{split}.json"
        if cand.is_file():
            return cand
        if splits:
            raise FileNotFoundError(f"{p}: no transforms_{split}.json (split files here: {', '.join(splits)})")
        if single.is_file():
            logger.info("%s: no split files (transforms_*.json); split=%r reads the whole transforms.json", p,
                        split)
            return single
        raise FileNotFoundError(f"{p}: no transforms_{split}.json and no transforms.json")
    if single.is_file():
        return single
    if splits:
        raise FileNotFoundError(f"{p}: no transforms.json; pass split= one of {', '.join(splits)} "
                                f"(transforms_<split>.json)")
    raise FileNotFoundError(f"{p}: no transforms.json (nor transforms_<split>.json) found")


def _resolve_image(base: Path, file_path: str) -> Optional[Path]:
    rel = Path(file_path.replace("\\", "/"))
    p = rel if rel.is_absolute() else base / rel
    if p.is_file():
        return p
    for ext in IMAGE_EXTENSIONS:  # Blender NeRF sets: "./train/r_0" -> train/r_0.png
        for e in (ext, ext.upper()):
            q = p.with_name(p.name + e)
            if q.is_file():
                return q
    return None


def _load_json(path: Path) -> Dict[str, Any]:
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text (JSON) file") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a JSON object with a 'frames' list, got {type(meta).__name__}")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{path}: no 'frames' list (or it is empty)")
    return meta


def frames_from_nerf(json_path: Union[str, Path], undistort: bool = True, background: str = "white"
                     ) -> List[Frame]:
    """Frames of a NeRF transforms json, sorted by file name (natural order), entries without image skipped.

    Args:
        json_path: the ``transforms*.json`` file.
        undistort: undistort images with radial-tangential distortion (K unchanged); False ignores it (logged).
        background: colour of transparent pixels of RGBA images, ``white`` or ``black``.

    Returns:
        Frames (no depth) with K in pixel-centre coordinates and OpenCV-axes camera-to-world poses.

    Raises:
        FileNotFoundError: the json is missing, or none of its images exists.
        ValueError: bad json, a frame without ``file_path`` / ``transform_matrix``, a bad matrix, missing or
            unsupported intrinsics (the message names the json and the frame).
    """
    json_path = Path(json_path)
    if not json_path.is_file():
        raise FileNotFoundError(f"NeRF transforms file not found: {json_path}")
    if background not in ("white", "black"):
        raise ValueError(f"background must be 'white' or 'black', got {background!r}")
    meta = _load_json(json_path)
    base = json_path.parent
    entries = []
    for i, fr in enumerate(meta["frames"]):
        what = f"{json_path}: frames[{i}]"
        if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
            raise ValueError(f"{what}: no file_path string")
        if "transform_matrix" not in fr:
            raise ValueError(f"{what} ({fr['file_path']}): no transform_matrix")
        entries.append((fr["file_path"], i, fr))
    entries.sort(key=lambda e: (_natural_key(e[0]), e[1]))
    frames: List[Frame] = []
    missing: List[str] = []
    warned = False
    for file_path, i, fr in entries:
        what = f"{json_path}: frames[{i}] ({file_path})"
        image = _resolve_image(base, file_path)
        if image is None:
            missing.append(file_path)
            continue
        c2w = cam2world_from_nerf(fr["transform_matrix"], what)
        K, dist, _ = nerf_camera(meta, fr, read_image_size(image), what)
        has_dist = bool(np.any(dist != 0))
        if has_dist and not undistort and not warned:
            logger.warning("%s: distortion k1 k2 p1 p2 k3 = %s is ignored (undistort=False): the geometry is "
                           "not pinhole", json_path, " ".join(f"{v:g}" for v in dist))
            warned = True
        reader = functools.partial(read_nerf_image, str(image), background, K,
                                   dist if (undistort and has_dist) else None)
        frames.append(Frame(image.stem, reader, K, c2w))
    if missing:
        logger.warning("%s: %d of %d frames have no image file and are skipped (first: %s)", json_path,
                       len(missing), len(entries), missing[0])
    if not frames:
        raise FileNotFoundError(f"{json_path}: none of the {len(entries)} frames' images exists (first: "
                                f"{base / missing[0]})")
    if any(("depth_file_path" in fr or "depth_path" in fr) for _, _, fr in entries):
        logger.info("%s: frames name depth files (depth_file_path / depth_path); they are not read (no depth)",
                    json_path)
    return frames


class NerfDataset(PosedFramesDataset):
    """Samples of a NeRF / instant-ngp capture (poses and K, no depth, no flow).

    Args:
        path: the folder holding ``transforms.json`` (or ``transforms_<split>.json``), or the json itself.
        num_views: views per sample, the source included.
        size: output ``(W, H)``; None keeps the native size.
        split: ``train`` / ``val`` / ``test`` / ...: read ``transforms_<split>.json`` of the folder (the NeRF
            convention); a folder without split files reads its ``transforms.json`` for any split (logged).
            None (default): ``transforms.json``.
        undistort: undistort images with ``k1 k2 p1 p2 k3`` (OpenCV, the same K); False ignores the distortion
            (logged once).
        background: ``white`` (default, the NeRF convention) or ``black``: the colour that transparent pixels of
            RGBA images are composited on.
        **kw: grouping and other options of :class:`PosedFramesDataset` (default ``grouping="gap"`` over the
            frames sorted by file name; ``grouping="baseline"`` with ``min_baseline`` / ``max_baseline`` in the
            capture's units).
    """

    def __init__(self, path: Union[str, Path], num_views: int = 2, size: Optional[Tuple[int, int]] = (320, 256),
                 split: Optional[str] = None, undistort: bool = True, background: str = "white", **kw: Any):
        json_path = find_transforms(path, split)
        frames = frames_from_nerf(json_path, undistort=undistort, background=background)
        stem = json_path.stem
        seq = json_path.parent.name or "nerf"
        if stem != "transforms":
            seq = f"{seq}_{stem[len('transforms_'):] if stem.startswith('transforms_') else stem}"
        self.json_path = json_path
        super().__init__({seq: frames}, num_views=num_views, size=size, **kw)
