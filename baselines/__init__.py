"""Baselines run through the same metrics as the networks: the classic SIFT / 8-point / plane-sweep-SGM pipeline
(``baselines.classic``) and COLMAP through pycolmap (``baselines.colmap``, imported lazily because it loads
pycolmap)."""

from baselines.classic import ClassicFailure, ClassicMethod, estimate_pose, plane_sweep_sgm

__all__ = ["ClassicMethod", "ClassicFailure", "estimate_pose", "plane_sweep_sgm"]
