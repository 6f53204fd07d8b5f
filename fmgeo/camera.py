"""Pinhole camera helpers: pixel grids, intrinsics scaling, projection and back-projection.

Pixel ``(u, v)`` = (column, row); pixel centres sit at integer coordinates, so the top-left pixel centre is
``(0, 0)`` and the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.

The pixel grid is kornia's ``create_meshgrid`` (unnormalised: integer pixel centres, as fmgeo). Projection and
back-projection stay fmgeo's own (``K X`` and ``K^-1 [u, v, 1]``): kornia's ``camera.project_points`` and
``depth.depth_to_3d_v2`` drop the skew ``K[0, 1]``, which fmgeo's intrinsics may have; they agree to 1e-14 at
zero skew (tested).
"""

from __future__ import annotations

from typing import Optional, Union

import torch
from kornia.utils import create_meshgrid

from ._checks import check_batch, check_intrinsics, check_same_dtype, check_tensor

__all__ = [
    "pixel_grid",
    "scale_intrinsics",
    "project_points",
    "unproject_depth",
    "normalize_pixels",
]


def pixel_grid(H: int, W: int, device: Optional[Union[str, torch.device]] = None,
               dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """Pixel coordinates of every pixel centre.

    Args:
        H: image height in pixels.
        W: image width in pixels.
        device: device of the result.
        dtype: floating dtype of the result (default: torch's default dtype).

    Returns:
        ``(1, 2, H, W)`` with channel 0 = u (column index) and channel 1 = v (row index).

    Example:
        >>> pixel_grid(2, 3)[0, :, 1, 2]
        tensor([2., 1.])
    """
    if torch.jit.is_tracing():  # sizes read from traced tensors' shapes arrive as 0-d tensors; bake them in
        H, W = int(H), int(W)
    if isinstance(H, bool) or not isinstance(H, int) or H <= 0:
        raise ValueError(f"H must be a positive int, got {H!r}")
    if isinstance(W, bool) or not isinstance(W, int) or W <= 0:
        raise ValueError(f"W must be a positive int, got {W!r}")
    dtype = dtype or torch.get_default_dtype()
    device = torch.device(device) if device is not None else torch.device("cpu")
    return create_meshgrid(H, W, normalized_coordinates=False, device=device, dtype=dtype).permute(0, 3, 1, 2)


def normalize_pixels(pix: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Convert pixel coordinates to ``grid_sample`` coordinates for ``align_corners=True``.

    Pixel centre 0 maps to -1 and pixel centre ``W - 1`` to +1 (``u_n = 2 u / (W - 1) - 1``). A size of 1 maps
    its only pixel to 0.

    Args:
        pix: ``(..., 2)`` pixel coordinates ``(u, v)``.
        H: image height.
        W: image width.

    Returns:
        ``(..., 2)`` normalised coordinates.
    """
    sx = 2.0 / (W - 1) if W > 1 else 0.0
    sy = 2.0 / (H - 1) if H > 1 else 0.0
    scale = torch.tensor([sx, sy], dtype=pix.dtype, device=pix.device)
    offset = torch.tensor([-1.0 if W > 1 else 0.0, -1.0 if H > 1 else 0.0], dtype=pix.dtype, device=pix.device)
    return pix * scale + offset


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Intrinsics of an image resized by ``(sx, sy)``.

    With pixel centres at integer coordinates, a resize maps ``u' = sx (u + 0.5) - 0.5``, so
    ``fx' = sx fx``, ``cx' = sx (cx + 0.5) - 0.5`` (same for y, and the skew scales with ``sx``).

    Args:
        K: ``(..., 3, 3)`` intrinsics in pixels of the original image.
        sx: horizontal scale factor ``W' / W``.
        sy: vertical scale factor ``H' / H``.

    Returns:
        ``(..., 3, 3)`` intrinsics in pixels of the resized image.

    Example:
        >>> K = torch.tensor([[[100., 0., 159.5], [0., 100., 127.5], [0., 0., 1.]]])
        >>> scale_intrinsics(K, 0.5, 0.5)[0, :2]
        tensor([[50.0000,  0.0000, 79.5000],
                [ 0.0000, 50.0000, 63.5000]])
    """
    check_tensor(K, "K", ("...", 3, 3))
    for name, s in (("sx", sx), ("sy", sy)):
        if not isinstance(s, (int, float)) or isinstance(s, bool) or not s > 0 or s == float("inf"):
            raise ValueError(f"{name} must be a positive finite number, got {s!r}")
    S = torch.tensor([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]],
                     dtype=K.dtype, device=K.device)
    return S @ K


def project_points(X: torch.Tensor, K: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Project camera-frame points to pixels.

    Args:
        X: ``(B, N, 3)`` points in the camera frame.
        K: ``(B, 3, 3)`` intrinsics (a batch of 1 broadcasts).
        eps: the depth magnitude below which ``z`` is replaced by ``+-eps`` (keeps values finite; such points are
            not meaningfully projectable and should be masked by the caller).

    Returns:
        ``(B, N, 2)`` pixel coordinates ``(u, v)``.
    """
    sx = check_tensor(X, "X", ("B", "N", 3))
    check_intrinsics(K, "K")
    check_batch({"X": sx["B"], "K": K.shape[0]})
    check_same_dtype({"X": X, "K": K})
    # not kornia's project_points / depth_to_3d_v2: both drop the skew K[0, 1] (u = fx x / z + cx), which fmgeo's
    # K may have (check_intrinsics allows it); with zero skew they agree to 1e-14
    x = X @ K.transpose(-2, -1)
    z = x[..., 2:]
    z = torch.where(z.abs() < eps, torch.where(z < 0, -eps, eps) * torch.ones_like(z), z)
    return x[..., :2] / z


def unproject_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Back-project a z-depth map to camera-frame 3-D points.

    Args:
        depth: ``(B, 1, H, W)`` z-depth (0 = invalid gives the point 0).
        K: ``(B, 3, 3)`` intrinsics of the depth map's pixels (a batch of 1 broadcasts).

    Returns:
        ``(B, 3, H, W)`` points ``X = depth * K^-1 [u, v, 1]``.
    """
    sd = check_tensor(depth, "depth", ("B", 1, "H", "W"))
    check_intrinsics(K, "K")
    check_batch({"depth": sd["B"], "K": K.shape[0]})
    check_same_dtype({"depth": depth, "K": K})
    return depth * _rays(K, sd["H"], sd["W"])  # K^-1 with its skew (kornia's depth_to_3d_v2 ignores it)


def _rays(K: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``K^-1 [u, v, 1]`` for every pixel: ``(B, 3, H, W)`` (no checks)."""
    pix = pixel_grid(H, W, device=K.device, dtype=K.dtype)
    ones = torch.ones_like(pix[:, :1])
    hom = torch.cat([pix, ones], dim=1).flatten(2)  # (1, 3, HW)
    K_inv: torch.Tensor = torch.linalg.inv(K)  # (torch.linalg is not annotated)
    return (K_inv @ hom).reshape(K.shape[0], 3, H, W)


def _homogeneous_grid(H: int, W: int, like: torch.Tensor) -> torch.Tensor:
    """``[u, v, 1]`` for every pixel: ``(1, 3, H, W)``."""
    pix = pixel_grid(H, W, device=like.device, dtype=like.dtype)
    return torch.cat([pix, torch.ones_like(pix[:, :1])], dim=1)
