"""Optional dependencies and the install extras that bring them.

``pip install fmd-sfm`` installs what ``fmgeo`` and the networks need (torch, kornia, numpy, tqdm): the geometry,
``fmnet.load()`` and ``FMD.predict`` on tensors. The rest comes with extras:

- ``cli``: OpenCV, Pillow, pycolmap, h5py, lz4, scikit-image: image and depth files, every dataset loader, the
  scene generator, COLMAP models (``fmnet.io``, ``fmnet.data``, ``fmnet.pipeline``, ``fmd infer / demo / eval``);
- ``baselines``: OpenCV and pycolmap (the classic pipeline and COLMAP, ``baselines``);
- ``train``: ``cli`` and TensorBoard (``fmd train``'s TensorBoard logs; ``fmnet.train`` itself, which ``fmd infer``
  and ``fmd eval`` use to read checkpoints, needs ``cli`` only);
- ``export``: onnx and onnxruntime (``fmd export --onnx --check``);
- ``all``: every one of them (what the README's commands install).

A package that needs an extra calls :func:`require_extra` when it is imported, so a missing one fails at once with
a :class:`MissingExtraError` naming the extra, not with a bare ``No module named 'cv2'`` deep inside.
"""

from __future__ import annotations

import importlib.util
from typing import Dict, Tuple

__all__ = ["DISTRIBUTION", "EXTRAS", "MissingExtraError", "require_extra", "missing_extra_message"]

DISTRIBUTION = "fmd-sfm"

# extra -> ((import name, distribution), ...)
EXTRAS: Dict[str, Tuple[Tuple[str, str], ...]] = {
    "cli": (("cv2", "opencv-python-headless"), ("PIL", "pillow"), ("pycolmap", "pycolmap"), ("h5py", "h5py"),
            ("lz4", "lz4"), ("skimage", "scikit-image")),
    "baselines": (("cv2", "opencv-python-headless"), ("pycolmap", "pycolmap")),
    "train": (("cv2", "opencv-python-headless"), ("PIL", "pillow"), ("pycolmap", "pycolmap"), ("h5py", "h5py"),
              ("lz4", "lz4"), ("skimage", "scikit-image"), ("tensorboard", "tensorboard")),
    "export": (("onnx", "onnx"), ("onnxruntime", "onnxruntime")),
    "viewer": (("viser", "viser"), ("trimesh", "trimesh")),
}


class MissingExtraError(ModuleNotFoundError):
    """An optional dependency is not installed; the message names the extra that installs it."""


def _importable(module: str) -> bool:
    """Whether ``module`` is installed (found, not imported: keeps ``fmd --help`` fast)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require_extra(extra: str, what: str) -> None:
    """Raise :class:`MissingExtraError` unless every module of ``extra`` imports.

    Args:
        extra: a key of :data:`EXTRAS`.
        what: who needs it, for the message (e.g. ``"fmnet.data"`` or ``"fmd infer"``).
    """
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; expected one of {sorted(EXTRAS)}")
    missing = [(mod, dist) for mod, dist in EXTRAS[extra] if not _importable(mod)]
    if missing:
        names = ", ".join(dist for _, dist in missing)
        raise MissingExtraError(f"{what} needs the optional dependencies {names}, which are not installed: "
                                f"pip install '{DISTRIBUTION}[{extra}]' (or '{DISTRIBUTION}[all]')",
                                name=missing[0][0])


def missing_extra_message(exc: ImportError) -> str | None:
    """A one-line install hint for an ImportError of an optional dependency, or None for any other module."""
    if isinstance(exc, MissingExtraError):
        return str(exc)
    top = (getattr(exc, "name", None) or "").split(".")[0]
    for extra in ("baselines", "cli", "train", "export"):
        for mod, dist in EXTRAS[extra]:
            if mod == top:
                return (f"the optional dependency {dist} is not installed: pip install '{DISTRIBUTION}[{extra}]' "
                        f"(or '{DISTRIBUTION}[all]')")
    return None
