"""Rendered test scenes for the baselines: a textured room with boxes, ray-cast exactly (real geometry).

Textures are photographs bundled with scikit-image; every pixel has its exact z-depth. Cameras are pinhole with
pixel centres at integer coordinates; poses are camera-to-world ``(4, 4)``, and ``T_tgt_src = inv(T_tgt) @ T_src``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import skimage.data


@functools.lru_cache(maxsize=None)
def _texture(name: str) -> np.ndarray:
    """A bundled photograph as ``(h, w, 3)`` float32 in [0, 1], decoded once per process (read-only)."""
    im = getattr(skimage.data, name)()
    if im.ndim == 2:
        im = np.stack([im] * 3, axis=-1)
    out = im[..., :3].astype(np.float32) / 255.0
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class Quad:
    """A textured rectangle ``origin + s * e1 + u * e2`` for ``s, u`` in [0, 1]."""

    origin: tuple
    e1: tuple
    e2: tuple
    texture: str


ROOM = (
    Quad((-4.0, -3.0, 7.0), (8.0, 0.0, 0.0), (0.0, 5.0, 0.0), "astronaut"),   # back wall
    Quad((-4.0, 2.0, 1.0), (8.0, 0.0, 0.0), (0.0, 0.0, 6.0), "gravel"),      # floor (y down)
    Quad((-4.0, -3.0, 1.0), (0.0, 0.0, 6.0), (0.0, 5.0, 0.0), "brick"),      # left wall
    Quad((4.0, -3.0, 1.0), (0.0, 0.0, 6.0), (0.0, 5.0, 0.0), "coffee"),      # right wall
    Quad((-1.6, 0.4, 3.6), (1.4, 0.0, 0.0), (0.0, 1.6, 0.0), "chelsea"),     # box front
    Quad((-0.2, 0.4, 3.6), (0.0, 0.0, 1.2), (0.0, 1.6, 0.0), "rocket"),      # box side
    Quad((-1.6, 0.4, 3.6), (1.4, 0.0, 0.0), (0.0, 0.0, 1.2), "grass"),       # box top
    Quad((0.8, -0.6, 4.6), (1.6, 0.0, 0.0), (0.0, 2.6, 0.0), "immunohistochemistry"),  # pillar front
    Quad((0.8, -0.6, 4.6), (0.0, 0.0, 1.0), (0.0, 2.6, 0.0), "hubble_deep_field"),     # pillar side
)


def intrinsics(width: int = 320, height: int = 256, focal: float = 0.9) -> np.ndarray:
    """Pinhole K with ``fx = fy = focal * width`` and the principal point at the image centre."""
    f = focal * width
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def rotation(axis_angle) -> np.ndarray:
    """Rodrigues' formula for an axis-angle vector (radians)."""
    w = np.asarray(axis_angle, dtype=np.float64)
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def cam2world(axis_angle=(0.0, 0.0, 0.0), position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera-to-world ``(4, 4)`` from a rotation (axis-angle, radians) and the camera centre."""
    T = np.eye(4)
    T[:3, :3] = rotation(axis_angle)
    T[:3, 3] = position
    return T


def render(T_cam2world: np.ndarray, K: np.ndarray, width: int, height: int, quads=ROOM,
           supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the textured quads.

    Returns:
        ``(image (H, W, 3) uint8, depth (H, W) float32 z-depth, 0 where no surface)``.
    """
    s = supersample
    Hs, Ws = height * s, width * s
    v, u = np.mgrid[0:Hs, 0:Ws].astype(np.float64)
    u = (u + 0.5) / s - 0.5
    v = (v + 0.5) / s - 0.5
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
    R, c = T_cam2world[:3, :3], T_cam2world[:3, 3]
    rays = rays_cam @ R.T
    best = np.full((Hs, Ws), np.inf)
    color = np.zeros((Hs, Ws, 3))  # float64, as the bilinear samples
    for q in quads:
        o, e1, e2 = (np.asarray(x, np.float64) for x in (q.origin, q.e1, q.e2))
        n = np.cross(e1, e2)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((o - c) @ n) / denom
        p = c + lam[..., None] * rays - o
        a = p @ e1 / (e1 @ e1)
        b = p @ e2 / (e2 @ e2)
        hit = np.isfinite(lam) & (lam > 1e-6) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (lam < best)
        tex = _texture(q.texture)
        th, tw = tex.shape[:2]
        # texture coordinates: repeat the photo so texels stay near one pixel (sampled at the pixels the quad wins
        # only: the same values as over the whole frame, a fraction of the work)
        scale = 1.0
        tx = np.mod(a[hit] * (tw - 1) * scale, tw - 1)
        ty = np.mod(b[hit] * (th - 1) * scale, th - 1)
        x0 = np.clip(np.floor(tx).astype(int), 0, tw - 2)
        y0 = np.clip(np.floor(ty).astype(int), 0, th - 2)
        fx_, fy_ = (tx - x0)[..., None], (ty - y0)[..., None]
        col = ((1 - fx_) * (1 - fy_) * tex[y0, x0] + fx_ * (1 - fy_) * tex[y0, x0 + 1]
               + (1 - fx_) * fy_ * tex[y0 + 1, x0] + fx_ * fy_ * tex[y0 + 1, x0 + 1])
        color[hit] = col
        best[hit] = lam[hit]
    img = color.reshape(height, s, width, s, 3).mean(axis=(1, 3))
    # depth at pixel centres (z-depth = lam because rays have unit z in the camera)
    centre = best[s // 2::s, s // 2::s] if s % 2 == 1 else best.reshape(height, s, width, s).min(axis=(1, 3))
    depth = np.where(np.isfinite(centre), centre, 0.0).astype(np.float32)
    return (img * 255 + 0.5).clip(0, 255).astype(np.uint8), depth


@dataclass(frozen=True)
class Sequence:
    """A rendered source view and targets with ground truth."""

    source: np.ndarray
    targets: list
    K: np.ndarray
    depth: np.ndarray
    T_tgt_src: list


def make_sequence(width: int = 320, height: int = 256, motions=None) -> Sequence:
    """Source at the origin looking down +z; targets with moderate motions (default: two).

    Args:
        width: image width.
        height: image height.
        motions: list of ``(axis_angle, position)`` of the target cameras (camera-to-world).
    """
    if motions is None:
        motions = [((0.02, -0.04, 0.01), (0.35, -0.05, 0.10)), ((-0.03, 0.05, -0.01), (-0.30, 0.08, 0.25))]
    K = intrinsics(width, height)
    T_src = cam2world()
    src, depth = render(T_src, K, width, height)
    targets, poses = [], []
    for aa, pos in motions:
        T = cam2world(aa, pos)
        img, _ = render(T, K, width, height)
        targets.append(img)
        poses.append(np.linalg.inv(T) @ T_src)
    return Sequence(src, targets, K, depth, poses)
