"""Relative poses on disk: 4x4 text matrices (``T_tgt_src``), TUM trajectory lines and COLMAP models.

All writers take the relative poses of the targets to one source, ``T_tgt_src (N, 4, 4)`` with
``X_tgt = R X_src + t`` (docs/conventions.md), and put the world frame at the source camera:

- 4x4 text: one block per target, a ``# target: NAME`` comment line then the 4 rows of ``T_tgt_src``.
- TUM (``timestamp tx ty tz qx qy qz qw``): the camera-to-world pose of every view, ``cam2world = inv(T_tgt_src)``,
  the source first with the identity; quaternions in TUM's x, y, z, w order. The timestamp is the image name when
  it is a number (TUM's own ``1305031102.175304.png``), else the view index.
- COLMAP (through pycolmap): one shared ``PINHOLE`` camera of the images' size, one image per view with
  ``cam_from_world = T_tgt_src`` (the source's is the identity), trivial rigs and frames as COLMAP 3.12+/pycolmap 4
  require, and optionally 3-D points with colours and their 2-D observations. COLMAP puts pixel centres at
  half-integers, so ``cx_colmap = cx + 0.5`` (and every observation ``u_colmap = u + 0.5``).
  :func:`colmap_relative_poses` reads the poses back as ``T_tgt_src = cam_from_world_tgt @ inv(cam_from_world_src)``
  after checking that each named image's camera has the size of the image file.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from fmnet.io.textfile import MAX_POSES_BYTES, read_text_file

__all__ = [
    "write_poses_txt",
    "read_poses_txt",
    "write_tum",
    "read_tum",
    "write_colmap_model",
    "consistent_observations",
    "read_colmap_model",
    "colmap_relative_poses",
    "check_colmap_camera_size",
    "printable_name",
    "colmap_image_name",
]


_UNPRINTABLE = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")  # control characters and line separators


def printable_name(name: str) -> str:
    """An image name safe inside one line of fmd's text files (``poses.txt``, ``poses_tum.txt``): control
    characters (newline, tab, ...) and Unicode line separators become ``_``."""
    return _UNPRINTABLE.sub("_", str(name))


def colmap_image_name(name: str) -> str:
    """An image name as fmd writes it into a COLMAP model: :func:`printable_name` with whitespace also ``_``
    (COLMAP's text format ends a name at the first space)."""
    return re.sub(r"\s", "_", printable_name(name))


def _as_poses(T, name: str = "T_tgt_src") -> np.ndarray:
    arr = T.detach().cpu().numpy() if hasattr(T, "detach") else np.asarray(T)
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (N, 4, 4), got shape {np.shape(T)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds non-finite values")
    return arr


def _names(names: Sequence[str] | None, n: int, what: str) -> list[str]:
    if names is None:
        return [f"{what}{i}" for i in range(n)]
    names = [str(x) for x in names]
    if len(names) != n:
        raise ValueError(f"{what}_names has {len(names)} entries for {n} poses")
    return names


def _invert(T: np.ndarray) -> np.ndarray:
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3:] = -np.swapaxes(R, -1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


def write_poses_txt(path: str | Path, T_tgt_src, target_names: Sequence[str] | None = None,
                    source_name: str | None = None, unit: str = "unit-length translation") -> Path:
    """Write ``T_tgt_src`` as 4x4 text blocks, one per target.

    Args:
        path: output file.
        T_tgt_src: ``(N, 4, 4)`` poses mapping source-camera points into each target camera.
        target_names: ``N`` names (image files) written in the ``# target:`` lines.
        source_name: the source image's name, written in the header.
        unit: what a translation of 1 means, written in the header.
    """
    T = _as_poses(T_tgt_src)
    names = _names(target_names, T.shape[0], "target")
    lines = [f"# T_tgt_src: X_tgt = R X_src + t, source: {printable_name(source_name or 'source')}, translation "
             f"unit: {printable_name(unit)}"]
    for name, M in zip(names, T):
        lines.append(f"# target: {printable_name(name)}")
        lines.extend(" ".join(f"{v:.9g}" for v in row) for row in M)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def read_poses_txt(path: str | Path) -> tuple[list[str], np.ndarray]:
    """Read a file written by :func:`write_poses_txt` (or any file of 4x4 matrices, 4 rows each).

    Returns:
        ``(names, T)``: target names (``target<i>`` where a block has none) and ``(N, 4, 4)`` float64 poses.

    Raises:
        FileNotFoundError: missing file.
        ValueError: a row without 4 numbers, a row count not a multiple of 4, or a last row other than 0 0 0 1.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"pose file {str(path)!r} does not exist")
    names, rows, pending = [], [], None
    for lineno, line in enumerate(read_text_file(path, MAX_POSES_BYTES, "pose file").splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            if line.startswith("# target:"):
                pending = line.split(":", 1)[1].strip()
            continue
        try:
            row = [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            raise ValueError(f"{str(path)!r} line {lineno}: not numbers: {line!r}") from None
        if len(row) != 4:
            raise ValueError(f"{str(path)!r} line {lineno}: {len(row)} numbers, expected 4 per matrix row")
        if len(rows) % 4 == 0:
            names.append(pending if pending is not None else f"target{len(names)}")
            pending = None
        rows.append(row)
    if not rows or len(rows) % 4:
        raise ValueError(f"{str(path)!r}: {len(rows)} matrix rows, expected a positive multiple of 4")
    T = np.array(rows, dtype=np.float64).reshape(-1, 4, 4)
    if not np.allclose(T[:, 3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{str(path)!r}: a matrix's last row is not 0 0 0 1")
    return names, T


def _timestamp(name: str, index: int) -> str:
    stem = Path(name).stem
    try:
        float(stem)
        return stem
    except ValueError:
        return str(index)


def write_tum(path: str | Path, T_tgt_src, target_names: Sequence[str] | None = None,
              source_name: str | None = None) -> Path:
    """Write the views' camera-to-world poses (world = source camera) as TUM lines.

    Args:
        path: output file.
        T_tgt_src: ``(N, 4, 4)`` relative poses of the targets.
        target_names: ``N`` image names (used as timestamps when numeric).
        source_name: the source image name.

    Returns:
        ``path``; the file has ``N + 1`` lines after its comment header, the source first.
    """

    T = _as_poses(T_tgt_src)
    names = [printable_name(n) for n in [source_name or "source"] + _names(target_names, T.shape[0], "target")]
    cam2world = np.concatenate([np.eye(4)[None], _invert(T)])
    lines = ["# timestamp tx ty tz qx qy qz qw  (camera-to-world, world = source camera "
             f"{names[0]}; views: {' '.join(names)})"]
    for i, (name, M) in enumerate(zip(names, cam2world)):
        q = _fmgeo().matrix_to_quaternion(torch.from_numpy(M[:3, :3]))[[1, 2, 3, 0]].numpy()  # wxyz -> xyzw, w >= 0
        lines.append(" ".join([_timestamp(name, i)] + [f"{v:.9g}" for v in (*M[:3, 3], *q)]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _fmgeo():
    """fmgeo, imported on first use (its quaternion conversions are the project's one implementation)."""
    import fmgeo

    return fmgeo


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read TUM trajectory lines ``timestamp tx ty tz qx qy qz qw``.

    Returns:
        ``(timestamps (M,) float64, cam2world (M, 4, 4) float64)``.

    Raises:
        FileNotFoundError: missing file.
        ValueError: a line without 8 numbers or a zero quaternion.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"TUM file {str(path)!r} does not exist")
    stamps, poses = [], []
    for lineno, line in enumerate(read_text_file(path, MAX_POSES_BYTES, "TUM file").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise ValueError(f"{str(path)!r} line {lineno}: not numbers: {line!r}") from None
        if len(vals) != 8:
            raise ValueError(f"{str(path)!r} line {lineno}: {len(vals)} values, expected 8 "
                             "(timestamp tx ty tz qx qy qz qw)")
        x, y, z, w = vals[4:]
        n = (x * x + y * y + z * z + w * w) ** 0.5
        if not n > 0:
            raise ValueError(f"{str(path)!r} line {lineno}: zero quaternion")
        M = np.eye(4)
        M[:3, :3] = _fmgeo().quaternion_to_matrix(torch.tensor([w, x, y, z], dtype=torch.float64)).numpy()
        M[:3, 3] = vals[1:4]
        stamps.append(vals[0])
        poses.append(M)
    return np.array(stamps, dtype=np.float64), np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


def consistent_observations(points, observations, K, T_tgt_src, size: tuple[int, int] | None = None,
                            max_error: float = 2.0) -> list[np.ndarray]:
    """The observations of 3-D points that the cameras explain: each kept only where the point, projected with the
    view's pose and ``K``, lands within ``max_error`` pixels of it (and in front of the camera, inside the image).

    A COLMAP model whose tracks disagree with its own cameras has a large reprojection error (an observation from
    optical flow that the pose and depth do not explain); this keeps the ones that agree.

    Args:
        points: ``(M, 3)`` points in the source camera frame (the world frame).
        observations: ``N + 1`` arrays ``(M, 2)`` of pixels (this project's convention), NaN where a view does not
            see the point, source first.
        K: ``(3, 3)`` intrinsics of every view.
        T_tgt_src: ``(N, 4, 4)`` poses of the targets (the source's is the identity).
        size: optional ``(W, H)``: observations outside ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` are dropped too.
        max_error: the largest distance, in pixels, between an observation and the projection.

    Returns:
        ``N + 1`` arrays ``(M, 2)`` float64, NaN where an observation was dropped.

    Raises:
        ValueError: shapes that do not match, a negative ``max_error``.
    """
    if not max_error >= 0:
        raise ValueError(f"max_error must be >= 0 pixels, got {max_error}")
    T = _as_poses(T_tgt_src)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    Kn = K.detach().cpu().numpy() if hasattr(K, "detach") else np.asarray(K, dtype=np.float64)
    obs = [np.asarray(o, dtype=np.float64).reshape(-1, 2) for o in observations]
    if len(obs) != T.shape[0] + 1 or any(o.shape[0] != pts.shape[0] for o in obs):
        raise ValueError(f"observations must be {T.shape[0] + 1} arrays of ({pts.shape[0]}, 2) (source first)")
    out = []
    for M, o in zip(np.concatenate([np.eye(4)[None], T]), obs):
        X = pts @ M[:3, :3].T + M[:3, 3]
        uvw = X @ Kn.T
        z = uvw[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = uvw[:, :2] / z[:, None]
        keep = np.isfinite(o).all(1) & (z > 1e-12) & (np.linalg.norm(proj - o, axis=1) <= max_error)
        if size is not None:
            w, h = size
            keep &= (o[:, 0] >= -0.5) & (o[:, 0] <= w - 0.5) & (o[:, 1] >= -0.5) & (o[:, 1] <= h - 0.5)
        out.append(np.where(keep[:, None], o, np.nan))
    return out


def write_colmap_model(folder: str | Path, K, size: tuple[int, int], T_tgt_src,
                       target_names: Sequence[str] | None = None, source_name: str | None = None,
                       binary: bool = False, points=None, colors=None, observations=None) -> Path:
    """Write the views as a COLMAP sparse model (cameras, images, rigs, frames, points) through pycolmap.

    Args:
        folder: output folder (created); ``cameras.txt`` etc. are written into it.
        K: ``(3, 3)`` intrinsics in this project's convention, in pixels of images of ``size``.
        size: ``(W, H)`` of the images the model describes (the files it names: a reader refuses a mismatch).
        T_tgt_src: ``(N, 4, 4)`` relative poses; the source gets the identity.
        target_names: ``N`` image names (COLMAP identifies images by name; written as :func:`colmap_image_name`:
            whitespace and control characters become ``_``).
        source_name: the source image's name.
        binary: write ``.bin`` files instead of ``.txt``.
        points: optional ``(M, 3)`` 3-D points in the source camera frame (the model's world frame).
        colors: optional ``(M, 3)`` uint8 RGB of the points (default grey).
        observations: optional ``N + 1`` arrays ``(M, 2)``, the pixel (this project's convention) at which each
            view sees each point, NaN where it does not (source first). Default: the source sees every point
            where it projects, the targets see none.

    Returns:
        ``folder``; ``pycolmap.Reconstruction(folder)`` reads it back.
    """
    import pycolmap

    T = _as_poses(T_tgt_src)
    names = [colmap_image_name(n) for n in [source_name or "source"] + _names(target_names, T.shape[0], "target")]
    if len(set(names)) != len(names):
        raise ValueError(f"COLMAP image names must be unique, got {names}")
    Kn = K.detach().cpu().numpy() if hasattr(K, "detach") else np.asarray(K, dtype=np.float64)
    if Kn.shape != (3, 3) or not np.isfinite(Kn).all():
        raise ValueError(f"K must be a finite (3, 3) matrix, got shape {Kn.shape}")
    w, h = int(size[0]), int(size[1])
    rec = pycolmap.Reconstruction()
    params = [float(Kn[0, 0]), float(Kn[1, 1]), float(Kn[0, 2]) + 0.5, float(Kn[1, 2]) + 0.5]
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=w, height=h, params=params, camera_id=1))
    poses = np.concatenate([np.eye(4)[None], T])
    obs = None
    if points is not None:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(pts).all():
            raise ValueError("points hold non-finite values")
        cols = (np.full(pts.shape, 200, np.uint8) if colors is None else np.asarray(colors, np.uint8).reshape(-1, 3))
        if cols.shape != pts.shape:
            raise ValueError(f"colors must be {pts.shape} like points, got {cols.shape}")
        if observations is None:
            uvw = pts @ Kn.T
            src_obs = np.where(uvw[:, 2:] > 0, uvw[:, :2] / np.where(uvw[:, 2:] > 0, uvw[:, 2:], 1.0), np.nan)
            observations = [src_obs] + [np.full((pts.shape[0], 2), np.nan)] * T.shape[0]
        obs = [np.asarray(o, dtype=np.float64).reshape(-1, 2) for o in observations]
        if len(obs) != len(names) or any(o.shape[0] != pts.shape[0] for o in obs):
            raise ValueError(f"observations must be {len(names)} arrays of ({pts.shape[0]}, 2)")
        inside = [np.isfinite(o).all(1) & (o[:, 0] >= -0.5) & (o[:, 0] <= w - 0.5) & (o[:, 1] >= -0.5)
                  & (o[:, 1] <= h - 0.5) for o in obs]
        seen = np.stack(inside).any(0)
    for i, (name, M) in enumerate(zip(names, poses), 1):
        image = pycolmap.Image(name=name, camera_id=1, image_id=i)
        if obs is not None:
            sel = np.flatnonzero(inside[i - 1] & seen)
            image.points2D = pycolmap.Point2DList([pycolmap.Point2D(obs[i - 1][j] + 0.5) for j in sel])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(M[:3, :4]))
    if obs is not None:
        index = [np.cumsum(m) - 1 for m in (inside[v] & seen for v in range(len(names)))]
        for j in np.flatnonzero(seen):
            track = pycolmap.Track([pycolmap.TrackElement(v + 1, int(index[v][j])) for v in range(len(names))
                                    if inside[v][j]])
            rec.add_point3D(pts[j], track, cols[j])
        rec.update_point_3d_errors()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(folder))
    return folder


def _find_colmap_model(path: Path) -> Path:
    for cand in (path, path / "sparse", path / "sparse" / "0", path / "0", path / "colmap"):
        if all(any((cand / f"{n}.{e}").is_file() for e in ("bin", "txt")) for n in ("cameras", "images")):
            return cand
    raise FileNotFoundError(f"no COLMAP model (cameras and images .bin/.txt) in {str(path)!r} or its sparse/, "
                            "sparse/0/ or colmap/ subfolders")


def read_colmap_model(path: str | Path):
    """A ``pycolmap.Reconstruction`` from a model folder (or a folder holding ``sparse/0`` or ``colmap/``).

    Raises:
        FileNotFoundError: no model there.
        ValueError: pycolmap cannot read it.
    """
    import pycolmap

    folder = _find_colmap_model(Path(path))
    try:
        return pycolmap.Reconstruction(str(folder))
    except Exception as exc:  # pycolmap raises its own error types (IndexError for a camera / rig it lacks)
        hint = ("; an image refers to a camera (or rig) the model does not define"
                if isinstance(exc, (IndexError, KeyError)) else "")
        raise ValueError(f"COLMAP model {str(folder)!r} could not be read: {' '.join(str(exc).split())}"
                         f"{hint}") from None


def check_colmap_camera_size(camera, image_size: tuple[int, int], image: str, model: str) -> None:
    """Refuse a COLMAP camera whose size is not the image file's (the model describes other, e.g. resized or
    cropped, images: its intrinsics would be silently wrong).

    Raises:
        ValueError: naming the image, both sizes and the model.
    """
    cam = (int(camera.width), int(camera.height))
    if cam != tuple(int(v) for v in image_size):
        raise ValueError(f"COLMAP model {model!r}: camera {camera.camera_id} of {image} is {cam[0]}x{cam[1]} but the "
                         f"image is {image_size[0]}x{image_size[1]}; the model describes images of another size "
                         "(resized or cropped), so its intrinsics do not apply to these files")


def colmap_relative_poses(path: str | Path, source_name: str, target_names: Sequence[str],
                          image_sizes: dict[str, tuple[int, int]] | None = None, rec=None) -> np.ndarray:
    """``T_tgt_src (N, 4, 4)`` of named images of a COLMAP model (``cam_from_world_t @ inv(cam_from_world_s)``).

    Images are looked up by file name (the model's name, or its last path component). Translations are in the
    model's units.

    Args:
        path: the model folder (for messages, and read unless ``rec`` is given).
        source_name: the source image's file name.
        target_names: the targets' file names.
        image_sizes: optional ``name -> (W, H)`` of the image files: each image's camera must have that size.
        rec: an already read ``pycolmap.Reconstruction``.

    Raises:
        ValueError: an image missing from the model (or without a pose), a camera size mismatch.
    """
    rec = read_colmap_model(path) if rec is None else rec
    by_name = {}
    for im in rec.images.values():
        by_name.setdefault(im.name, im)
        by_name.setdefault(Path(im.name).name, im)
    for n in [source_name, *target_names]:  # fmd's own models write names as colmap_image_name
        for key in (n, Path(n).name):
            if key not in by_name and colmap_image_name(key) in by_name:
                by_name[key] = by_name[colmap_image_name(key)]
    names = [source_name, *target_names]
    missing = [n for n in names if Path(n).name not in by_name and n not in by_name]
    if missing:
        have = sorted(Path(im.name).name for im in rec.images.values())
        raise ValueError(f"--poses COLMAP model {str(path)!r} has no image named {', '.join(missing)} (it has "
                         f"{', '.join(have[:6])}{' ...' if len(have) > 6 else ''})")
    mats = []
    for n in names:
        im = by_name.get(n) or by_name[Path(n).name]
        if hasattr(im, "has_pose") and not im.has_pose:
            raise ValueError(f"--poses COLMAP model {str(path)!r}: image {n} is not registered (no pose)")
        if image_sizes is not None and n in image_sizes:
            check_colmap_camera_size(rec.cameras[im.camera_id], image_sizes[n], n, str(path))
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        M = np.eye(4)
        M[:3, :4] = np.asarray(cfw.matrix(), dtype=np.float64)
        mats.append(M)
    src = mats[0]
    return np.stack([M @ _invert(src) for M in mats[1:]]) if len(mats) > 1 else np.zeros((0, 4, 4))
