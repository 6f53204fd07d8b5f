"""Resizing/cropping of views to the network size with K adjusted, and photometric augmentation for training."""

from __future__ import annotations

from typing import Dict, Optional, Tuple

import cv2
import numpy as np
import torch

import fmgeo

__all__ = ["resize_crop", "resize_depth", "PhotometricAugmentation"]


def resize_depth(depth: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """Resize a depth map (0 = invalid) without inventing depths across discontinuities.

    Args:
        depth: (H, W) float32 depth.
        size: output ``(W, H)``.

    Returns:
        (H', W') float32 depth. Downscaling averages the valid depths of each output pixel's area and invalidates pixels whose average
    differs from the nearest sample by more than 3% (a depth edge inside the area). Upscaling uses nearest.
    """
    w, h = size
    if depth.shape[1] == w and depth.shape[0] == h:
        return depth
    nearest = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
    if w > depth.shape[1] or h > depth.shape[0]:
        return nearest
    valid = (depth > 0).astype(np.float32)
    num = cv2.resize(depth * valid, (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize(valid, (w, h), interpolation=cv2.INTER_AREA)
    avg = np.where(den > 0.999, num / np.maximum(den, 1e-6), 0.0)
    ok = (avg > 0) & (nearest > 0) & (np.abs(avg - nearest) <= 0.03 * nearest)
    return np.where(ok, avg, 0.0).astype(np.float32)


def resize_crop(image: np.ndarray, K: np.ndarray, size: Tuple[int, int], depth: Optional[np.ndarray] = None,
                mode: str = "crop") -> Tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
    """Bring one view to ``size`` and adjust its intrinsics.

    ``mode="crop"`` scales uniformly so the image covers ``size`` and crops the centre (no distortion of the
    pixel aspect); ``mode="resize"`` scales x and y independently to ``size``. K follows
    :func:`fmgeo.scale_intrinsics` (pixel centres at integer coordinates), then the crop shifts ``cx, cy``.

    Args:
        image: (H, W, 3) RGB float32 in [0, 1].
        K: (3, 3) intrinsics of ``image``.
        size: output ``(W, H)``.
        depth: optional (H, W) z-depth of the same pixels (0 = invalid).
        mode: ``crop`` or ``resize``.

    Returns:
        image (H', W', 3), K (3, 3) float64, depth (H', W') or None.
    """
    if mode not in ("crop", "resize"):
        raise ValueError(f"mode must be 'crop' or 'resize', got {mode!r}")
    h, w = image.shape[:2]
    if depth is not None and depth.shape != (h, w):
        raise ValueError(f"depth size {depth.shape[1]}x{depth.shape[0]} differs from the image size {w}x{h}")
    out_w, out_h = int(size[0]), int(size[1])
    if mode == "resize":
        new_w, new_h = out_w, out_h
    else:
        s = max(out_w / w, out_h / h)
        new_w, new_h = max(out_w, int(round(w * s))), max(out_h, int(round(h * s)))
    sx, sy = new_w / w, new_h / h
    if (new_w, new_h) != (w, h):
        interp = cv2.INTER_AREA if sx < 1 and sy < 1 else cv2.INTER_LINEAR
        image = cv2.resize(image, (new_w, new_h), interpolation=interp)
        if depth is not None:
            depth = resize_depth(depth, (new_w, new_h))
    K = fmgeo.scale_intrinsics(torch.as_tensor(K, dtype=torch.float64), sx, sy).numpy()
    x0, y0 = (new_w - out_w) // 2, (new_h - out_h) // 2
    image = image[y0:y0 + out_h, x0:x0 + out_w]
    if depth is not None:
        depth = depth[y0:y0 + out_h, x0:x0 + out_w]
    K = K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return np.ascontiguousarray(image), K, (None if depth is None else np.ascontiguousarray(depth))


class PhotometricAugmentation:
    """Random photometric changes of the images of a sample (geometry and GT untouched).

    Each view gets its own brightness, contrast, gamma, per-channel colour gain and Gaussian noise (views of a
    real pair differ in exposure too); values stay in [0, 1].

    Args:
        brightness: multiplicative range, e.g. (0.8, 1.2).
        contrast: range of the contrast factor about the image mean.
        gamma: range of the gamma exponent.
        color: range of the per-channel gain.
        noise: range of the noise standard deviation.
        generator: optional ``torch.Generator`` (default: torch's global RNG, seeded per DataLoader worker).
    """

    def __init__(self, brightness=(0.8, 1.2), contrast=(0.8, 1.2), gamma=(0.8, 1.25), color=(0.9, 1.1),
                 noise=(0.0, 0.02), generator: Optional[torch.Generator] = None):
        for name, r in (("brightness", brightness), ("contrast", contrast), ("gamma", gamma), ("color", color),
                        ("noise", noise)):
            if len(r) != 2 or r[0] > r[1] or r[0] < 0:
                raise ValueError(f"{name} must be a (low, high) range with 0 <= low <= high, got {r}")
        self.brightness, self.contrast, self.gamma = brightness, contrast, gamma
        self.color, self.noise = color, noise
        self.generator = generator

    def _u(self, r, *shape) -> torch.Tensor:
        return r[0] + (r[1] - r[0]) * torch.rand(*shape, generator=self.generator)

    def images(self, images: torch.Tensor) -> torch.Tensor:
        """Augment (V, 3, H, W) images in [0, 1]; returns a new tensor."""
        v = images.shape[0]
        x = images.clamp(0, 1) ** self._u(self.gamma, v, 1, 1, 1)
        mean = x.mean((1, 2, 3), keepdim=True)
        x = (x - mean) * self._u(self.contrast, v, 1, 1, 1) + mean
        x = x * self._u(self.brightness, v, 1, 1, 1) * self._u(self.color, v, 3, 1, 1)
        x = x + torch.randn(x.shape, generator=self.generator) * self._u(self.noise, v, 1, 1, 1)
        return x.clamp_(0, 1).to(images.dtype)

    def __call__(self, sample: Dict[str, object]) -> Dict[str, object]:
        out = dict(sample)
        both = torch.cat([sample["source"][None], sample["targets"]], 0)
        aug = self.images(both)
        out["source"], out["targets"] = aug[0], aug[1:]
        return out
