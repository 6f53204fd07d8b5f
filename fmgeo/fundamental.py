"""Fundamental matrices from relative poses and dense epipolar lines.

Order: ``[x_t, 1]^T F [x_s, 1] = 0`` with ``F = K_t^-T [t]_x R K_s^-1`` for ``X_t = R X_s + t`` (kornia's
``x2^T F x1 = 0`` with image 1 = source).
"""

from __future__ import annotations

import torch
from kornia.geometry.epipolar import cross_product_matrix, fundamental_from_essential

from ._amp import autocast_geometry
from ._checks import check_batch, check_intrinsics, check_same_dtype, check_tensor
from .camera import _homogeneous_grid

__all__ = ["fundamental_from_pose", "epipolar_lines"]


@autocast_geometry
def fundamental_from_pose(K_src: torch.Tensor, K_tgt: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Fundamental matrix of a source/target camera pair.

    Built on kornia: ``E = [t]_x R`` and ``F = K_tgt^-T E K_src^-1`` (``fundamental_from_essential``). ``F`` keeps
    the scale of ``t`` (no normalisation); ``t = 0`` gives ``F = 0``, which the epipolar functions of fmgeo
    handle as a degenerate line.

    Args:
        K_src: ``(B, 3, 3)`` source intrinsics (a batch of 1 broadcasts).
        K_tgt: ``(B, 3, 3)`` target intrinsics (a batch of 1 broadcasts).
        R: ``(B, 3, 3)`` rotation of ``T_tgt_src``.
        t: ``(B, 3)`` translation of ``T_tgt_src``.

    Returns:
        ``(B, 3, 3)`` ``F`` with ``[x_t, 1]^T F [x_s, 1] = 0``.

    Example:
        >>> K = torch.tensor([[[100., 0., 50.], [0., 100., 40.], [0., 0., 1.]]])
        >>> F = fundamental_from_pose(K, K, torch.eye(3)[None], torch.tensor([[1., 0., 0.]]))
        >>> torch.linalg.matrix_rank(F).item()
        2
    """
    check_intrinsics(K_src, "K_src")
    check_intrinsics(K_tgt, "K_tgt")
    sR = check_tensor(R, "R", ("B", 3, 3))
    st = check_tensor(t, "t", ("B", 3))
    B = check_batch({"K_src": K_src.shape[0], "K_tgt": K_tgt.shape[0], "R": sR["B"], "t": st["B"]})
    check_same_dtype({"K_src": K_src, "K_tgt": K_tgt, "R": R, "t": t})
    E = cross_product_matrix(t) @ R
    E = E.expand(B, 3, 3)
    return fundamental_from_essential(E, K_src.expand(B, 3, 3), K_tgt.expand(B, 3, 3))


def _lines(F: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Unnormalised lines ``F [x, 1]``, ``(B, 3, H, W)`` (no checks)."""
    hom = _homogeneous_grid(H, W, F).flatten(2)  # (1, 3, HW)
    return (F @ hom).reshape(F.shape[0], 3, H, W)


@autocast_geometry
def epipolar_lines(F: torch.Tensor, H: int, W: int, normalize: bool = True) -> torch.Tensor:
    """Epipolar line in the target image of every source pixel.

    Args:
        F: ``(B, 3, 3)`` fundamental matrices (``[x_t, 1]^T F [x_s, 1] = 0``).
        H: source image height.
        W: source image width.
        normalize: scale each line ``(a, b, c)`` to ``a^2 + b^2 = 1`` (as ``cv2.computeCorrespondEpilines``) so
            that ``a u + b v + c`` is the signed pixel distance; degenerate lines (``a = b = 0``, e.g. ``t = 0``
            or the pixel at the epipole) are returned unscaled.

    Returns:
        ``(B, 3, H, W)`` lines ``(a, b, c)`` with ``a u_t + b v_t + c = 0``.
    """
    check_tensor(F, "F", ("B", 3, 3))
    for name, v in (("H", H), ("W", W)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    lines = _lines(F, H, W)
    if not normalize:
        return lines
    n2 = lines[:, 0:1] ** 2 + lines[:, 1:2] ** 2
    ok = n2 > 0
    scale = torch.where(ok, torch.where(ok, n2, torch.ones_like(n2)).rsqrt(), torch.ones_like(n2))
    return lines * scale
