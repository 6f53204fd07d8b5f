"""Baselines run through the same metrics as the networks: the classic SIFT / 8-point / plane-sweep-SGM pipeline
(``baselines.classic``) and COLMAP through pycolmap (``baselines.colmap``, imported lazily because it loads
pycolmap)."""

from fmnet.extras import require_extra

require_extra("baselines", "baselines")

from fmgeo._version import __version__
from baselines.classic import ClassicFailure, ClassicMethod, estimate_pose, plane_sweep_sgm

__all__ = ["ClassicMethod", "ClassicFailure", "ColmapMethod", "estimate_pose", "plane_sweep_sgm"]


def __getattr__(name: str):
    """``baselines.ColmapMethod`` loads pycolmap only when first asked for."""
    if name == "ColmapMethod":
        from baselines.colmap import ColmapMethod

        return ColmapMethod
    raise AttributeError(f"module 'baselines' has no attribute {name!r}")
