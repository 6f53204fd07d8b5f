"""Argument checks and conversions shared by the classic pipeline (images, intrinsics, poses)."""

from __future__ import annotations

import numpy as np
import torch
from fmgeo import check_intrinsics


def image_to_gray_tensor(image: np.ndarray | torch.Tensor, name: str = "image") -> torch.Tensor:
    """Convert an image to a grayscale float32 tensor in [0, 1].

    Args:
        image: ``(H, W, 3)`` or ``(H, W)`` uint8 numpy array, or ``(3, H, W)`` / ``(1, H, W)`` float tensor
            (or array) in [0, 1].
        name: argument name used in error messages.

    Returns:
        ``(H, W)`` float32 CPU tensor in [0, 1].

    Raises:
        ValueError: wrong type, shape, or non-finite values.
    """
    if isinstance(image, np.ndarray):
        arr = image
        if arr.dtype == np.uint8:
            if arr.ndim == 3 and arr.shape[2] == 3:
                t = torch.from_numpy(arr.astype(np.float32) / 255.0).permute(2, 0, 1)
            elif arr.ndim == 2:
                t = torch.from_numpy(arr.astype(np.float32) / 255.0)[None]
            else:
                raise ValueError(f"{name}: uint8 arrays must be (H, W, 3) or (H, W), got shape {arr.shape}")
        else:
            t = torch.from_numpy(np.ascontiguousarray(arr)).float()
    elif isinstance(image, torch.Tensor):
        t = image.detach().to("cpu", torch.float32)
    else:
        raise ValueError(f"{name}: expected a numpy array or a torch tensor, got {type(image).__name__}")
    if t.ndim == 2:
        t = t[None]
    if t.ndim != 3 or t.shape[0] not in (1, 3):
        raise ValueError(f"{name}: expected (3, H, W) or (1, H, W) float, or (H, W, 3) uint8, got shape "
                         f"{tuple(t.shape)}")
    if t.shape[1] < 16 or t.shape[2] < 16:
        raise ValueError(f"{name}: image of size {tuple(t.shape[1:])} is too small (need at least 16x16)")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: contains non-finite values")
    if t.shape[0] == 3:
        t = 0.299 * t[0] + 0.587 * t[1] + 0.114 * t[2]
    else:
        t = t[0]
    return t.clamp(0.0, 1.0).contiguous()


def gray_tensor_to_uint8(gray: torch.Tensor) -> np.ndarray:
    """``(H, W)`` float tensor in [0, 1] -> ``(H, W)`` uint8 numpy array."""
    return (gray.numpy() * 255.0 + 0.5).clip(0, 255).astype(np.uint8)


def check_intrinsics_3x3(K: np.ndarray | torch.Tensor, name: str = "K") -> torch.Tensor:
    """Check a single pinhole intrinsics matrix and return it as a float64 ``(3, 3)`` tensor.

    Raises:
        ValueError: wrong shape, non-finite entries, or a non-invertible / non-pinhole matrix.
    """
    Kt = torch.as_tensor(np.asarray(K) if not isinstance(K, torch.Tensor) else K).detach()
    Kt = Kt.to("cpu", torch.float64)
    if Kt.ndim == 3 and Kt.shape[0] == 1:
        Kt = Kt[0]
    if Kt.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3), got {tuple(Kt.shape)}")
    return check_intrinsics(Kt, name, batched=False)


def check_rotation(R: np.ndarray | torch.Tensor, name: str = "R") -> torch.Tensor:
    """Check a rotation matrix ``(3, 3)``; return float64."""
    Rt = torch.as_tensor(np.asarray(R) if not isinstance(R, torch.Tensor) else R).detach().to("cpu", torch.float64)
    if Rt.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3), got {tuple(Rt.shape)}")
    if not torch.isfinite(Rt).all():
        raise ValueError(f"{name}: contains non-finite values")
    err = (Rt.T @ Rt - torch.eye(3, dtype=torch.float64)).abs().max()
    if err > 1e-3 or torch.det(Rt) < 0:
        raise ValueError(f"{name}: not a rotation matrix (|R^T R - I| = {float(err):.2e}, det = {float(torch.det(Rt)):.3f})")
    return Rt


def check_translation(t: np.ndarray | torch.Tensor, name: str = "t") -> torch.Tensor:
    """Check a translation ``(3,)``; return float64."""
    tt = torch.as_tensor(np.asarray(t) if not isinstance(t, torch.Tensor) else t).detach().to("cpu", torch.float64)
    tt = tt.reshape(-1) if tt.shape in ((3, 1), (1, 3)) else tt
    if tt.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,), got {tuple(tt.shape)}")
    if not torch.isfinite(tt).all():
        raise ValueError(f"{name}: contains non-finite values")
    return tt
