"""Texture bank of the scene generator: photographs and procedural textures in one mip-mapped atlas.

The bank holds ``num_textures`` square tiles: random crops of the photographs bundled with scikit-image
(no download needed) and procedural textures (fractal value noise, stripes, checkers, marble, cells) with random
colours and scales. All tiles and their mip levels live in one atlas image so that every pixel of a rendered
frame is textured by a single ``grid_sample`` call, with trilinear filtering between mip levels (no aliasing of
distant surfaces, so the views of one scene stay photometrically consistent).
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from typing import List

import cv2
import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["TextureBank", "texture_bank", "procedural_texture", "photo_textures", "PHOTO_NAMES"]

logger = logging.getLogger(__name__)

# Photographs bundled with scikit-image 0.26 (checked offline; none needs a pooch download).
PHOTO_NAMES = ("astronaut", "coffee", "chelsea", "rocket", "brick", "grass", "gravel", "camera",
               "hubble_deep_field", "retina", "coins", "moon", "immunohistochemistry", "cell", "clock",
               "page", "text")
PROCEDURAL_KINDS = ("noise", "stripes", "checker", "marble", "cells")
_PAD = 2  # wrap-around border of every tile, so bilinear reads across a tile edge stay in the tile


def _value_noise(rng: np.random.Generator, size: int, octaves: int, base: int) -> np.ndarray:
    """Tileable fractal value noise in [0, 1], (size, size)."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = base * 2 ** o
        if cells > size:
            break
        grid = rng.random((cells, cells)).astype(np.float32)
        # periodic cubic upsampling: pad by wrap, resize, crop
        padded = np.pad(grid, 2, mode="wrap")
        scale = size / cells
        big = cv2.resize(padded, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
        off = int(round(2 * scale))
        out += amp * big[off:off + size, off:off + size]
        total += amp
        amp *= 0.55
    out /= total
    lo, hi = np.percentile(out, [1, 99])
    return np.clip((out - lo) / max(hi - lo, 1e-6), 0, 1)


def _palette(rng: np.random.Generator, t: np.ndarray, n_colors: int = 3) -> np.ndarray:
    """Map t in [0, 1] (H, W) to RGB through a random piecewise-linear palette."""
    cols = rng.random((n_colors, 3)).astype(np.float32)
    cols[0] *= rng.uniform(0.2, 0.7)  # one dark colour for contrast
    stops = np.linspace(0, 1, n_colors)
    return np.stack([np.interp(t, stops, cols[:, c]) for c in range(3)], -1).astype(np.float32)


def procedural_texture(rng: np.random.Generator, size: int, kind: str) -> np.ndarray:
    """One tileable procedural texture.

    Args:
        rng: random generator (consumed).
        size: side in texels.
        kind: one of ``noise``, ``stripes``, ``checker``, ``marble``, ``cells``.

    Returns:
        RGB float32 array (size, size, 3) in [0, 1].
    """
    if kind not in PROCEDURAL_KINDS:
        raise ValueError(f"kind must be one of {PROCEDURAL_KINDS}, got {kind!r}")
    yy, xx = np.meshgrid(np.arange(size, dtype=np.float32) / size, np.arange(size, dtype=np.float32) / size,
                         indexing="ij")
    noise = _value_noise(rng, size, octaves=5, base=int(rng.choice([2, 4, 8])))
    if kind == "noise":
        t = noise
    elif kind == "stripes":
        # integer frequencies keep the tile periodic
        fx, fy = int(rng.integers(0, 6)), int(rng.integers(1, 9))
        phase = 2 * math.pi * (fx * xx + fy * yy) + rng.uniform(1, 4) * noise
        t = 0.5 + 0.5 * np.sin(phase)
        t = np.where(t > rng.uniform(0.3, 0.7), 0.8 + 0.2 * noise, 0.2 * noise) if rng.random() < 0.5 else t
    elif kind == "checker":
        n = int(rng.choice([2, 4, 8, 16]))
        c = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float32)
        t = 0.15 + 0.7 * c + 0.15 * noise
    elif kind == "marble":
        f = int(rng.integers(1, 5))
        t = 0.5 + 0.5 * np.sin(2 * math.pi * f * (xx + yy) + rng.uniform(4, 10) * noise)
    else:  # cells: periodic Worley-like distance to random points
        n = int(rng.integers(6, 30))
        pts = rng.random((n, 2)).astype(np.float32)
        d = np.full((size, size), 10.0, np.float32)
        for px, py in pts:
            dx = np.abs(xx - px)
            dy = np.abs(yy - py)
            dx = np.minimum(dx, 1 - dx)
            dy = np.minimum(dy, 1 - dy)
            d = np.minimum(d, np.sqrt(dx * dx + dy * dy))
        t = np.clip(d * math.sqrt(n) * 1.2, 0, 1) * 0.8 + 0.2 * noise
    return _palette(rng, t.astype(np.float32), n_colors=int(rng.integers(2, 5)))


@functools.lru_cache(maxsize=1)
def _load_photos() -> List[np.ndarray]:
    import skimage.data as skdata

    photos = []
    for name in PHOTO_NAMES:
        try:
            img = getattr(skdata, name)()
        except Exception as exc:  # a missing optional photo only shrinks the bank
            logger.debug("skimage photo %s unavailable: %s", name, exc)
            continue
        img = np.asarray(img)
        if img.dtype == bool:
            img = img.astype(np.uint8) * 255
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, -1)
        photos.append(img[..., :3].astype(np.float32) / 255.0)
    return photos


def _split(items: list, split: str) -> list:
    """The ``train`` (even positions) or ``val`` (odd positions) half of a list, or all of it."""
    if split == "all":
        return list(items)
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'all', 'train' or 'val', got {split!r}")
    return list(items[0 if split == "train" else 1::2])


def photo_textures(rng: np.random.Generator, size: int, count: int, split: str = "all") -> List[np.ndarray]:
    """Random crops of the bundled photographs, recoloured for grey ones, each (size, size, 3) in [0, 1].

    ``split`` = ``"train"`` / ``"val"`` draws from disjoint halves of the photographs (alternate ones).
    """
    photos = _split(_load_photos(), split)
    out = []
    for _ in range(count if photos else 0):
        img = photos[int(rng.integers(len(photos)))]
        h, w = img.shape[:2]
        side = int(rng.uniform(0.35, 1.0) * min(h, w))
        y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        crop = cv2.resize(img[y0:y0 + side, x0:x0 + side], (size, size), interpolation=cv2.INTER_AREA)
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        if np.ptp(crop.reshape(-1, 3).mean(0)) < 0.02:  # grey photo: random colour tint
            crop = crop * (0.4 + 0.6 * rng.random(3).astype(np.float32))
        out.append(np.ascontiguousarray(crop, dtype=np.float32))
    return out


@dataclass(frozen=True)
class TextureBank:
    """Mip-mapped texture atlas.

    Attributes:
        atlas: (1, 3, HA, WA) float32 atlas holding every tile at every mip level.
        size: tile side at level 0 in texels.
        levels: number of mip levels (level l has side ``size / 2**l``).
        table: (count * levels, 4) per tile and level: normalised grid offset (x, y) and scale (x, y), so that
            texture coordinate f in [0, 1)^2 maps to the grid position ``offset + f * scale``.
        count: number of tiles.
    """

    atlas: torch.Tensor
    size: int
    levels: int
    table: torch.Tensor
    count: int

    def sample(self, tex: torch.Tensor, uv: torch.Tensor, lod: torch.Tensor) -> torch.Tensor:
        """Trilinear texture lookup.

        Args:
            tex: (P,) long tile index per point.
            uv: (P, 2) texture coordinates, one tile per unit (wrapped).
            lod: (P,) mip level (fractional; clamped to the available levels).

        Returns:
            (P, 3) RGB.
        """
        p = tex.shape[0]
        if p == 0:
            return uv.new_zeros(0, 3)
        lod = lod.clamp(0, self.levels - 1 - 1e-4)
        l0 = lod.floor()
        frac = (lod - l0).unsqueeze(0)
        base = tex * self.levels + l0.long()
        f = uv - uv.floor()
        t0 = self.table.index_select(0, base)
        t1 = self.table.index_select(0, base + 1)
        grid = torch.cat([torch.addcmul(t0[:, :2], f, t0[:, 2:]), torch.addcmul(t1[:, :2], f, t1[:, 2:])], 0)
        rgb = F.grid_sample(self.atlas, grid.view(1, 1, -1, 2), mode="bilinear", padding_mode="border",
                            align_corners=False)[0, :, 0]
        a, b = rgb[:, :p], rgb[:, p:]
        return torch.addcmul(a, b - a, frac).t()


def _build_atlas(tiles: List[np.ndarray], levels: int) -> TextureBank:
    size = tiles[0].shape[0]
    n = len(tiles)
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    heights = [rows * (size // 2 ** lev + 2 * _PAD) for lev in range(levels)]
    level_y = np.concatenate([[0], np.cumsum(heights)[:-1]]).astype(np.float64)
    atlas = np.zeros((int(sum(heights)), cols * (size + 2 * _PAD), 3), np.float32)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        img = tile
        for lev in range(levels):
            side = size // 2 ** lev
            if lev:
                img = img.reshape(side, 2, side, 2, 3).mean((1, 3))  # box filter (exact 2x2 average)
            cell = side + 2 * _PAD
            y0 = int(level_y[lev]) + r * cell
            x0 = c * cell
            atlas[y0:y0 + cell, x0:x0 + cell] = np.pad(img, ((_PAD, _PAD), (_PAD, _PAD), (0, 0)), mode="wrap")
    ha, wa = atlas.shape[:2]
    table = np.zeros((n * levels, 4), np.float64)
    for i in range(n):
        r, c = divmod(i, cols)
        for lev in range(levels):
            side = size // 2 ** lev
            cell = side + 2 * _PAD
            # pixel x = c*cell + PAD + f*side - 0.5 ; grid = (x + 0.5) * 2 / WA - 1 (align_corners=False)
            table[i * levels + lev] = [(c * cell + _PAD) * 2 / wa - 1, (level_y[lev] + r * cell + _PAD) * 2 / ha - 1,
                                       side * 2 / wa, side * 2 / ha]
    t = torch.from_numpy(atlas).permute(2, 0, 1).unsqueeze(0).contiguous()
    return TextureBank(atlas=t, size=size, levels=levels, table=torch.from_numpy(table).float(), count=n)


@functools.lru_cache(maxsize=4)
def texture_bank(num_textures: int = 40, size: int = 256, seed: int = 0, split: str = "all") -> TextureBank:
    """Build (once per process and arguments) the texture bank.

    About 40% of the tiles are photo crops, the rest procedural textures of every kind.

    Args:
        num_textures: number of tiles.
        size: tile side in texels (power of two).
        seed: seed of the crops, kinds, colours and patterns; the same seed gives the same bank everywhere.
        split: ``"all"``, or the disjoint halves ``"train"`` / ``"val"`` of the photographs and of the procedural
            kinds (``train``: noise, checker, cells; ``val``: stripes, marble).

    Returns:
        The :class:`TextureBank`.
    """
    if num_textures < 1:
        raise ValueError(f"num_textures must be >= 1, got {num_textures}")
    if size < 16 or size & (size - 1):
        raise ValueError(f"size must be a power of two >= 16, got {size}")
    rng = np.random.default_rng(seed)
    n_photo = int(round(0.4 * num_textures))
    tiles = photo_textures(rng, size, n_photo, split)
    kinds = _split(PROCEDURAL_KINDS, split)
    while len(tiles) < num_textures:
        kind = kinds[len(tiles) % len(kinds)]
        tiles.append(procedural_texture(rng, size, kind))
    levels = int(math.log2(size)) - 2  # down to 8x8 texels
    return _build_atlas(tiles, levels)
