"""A tiny ray-cast sequence with exact ground truth for the reconstruction tests (no data files, a second to make).

The scene: a textured back wall (slightly tilted) and a textured box in front of it, both carrying one random
noise texture at several scales (plenty of SIFT keypoints at 160x120). The camera slides sideways along x while it
looks at the scene (parallax in every frame). World = the first camera's frame at ``i = 0`` shifted; poses are
camera-to-world, OpenCV axes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SIZE = (160, 120)
_WALL_N = np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0])
_WALL_H = 6.0
_BOX = (np.array([-1.0, -0.5, 3.5]), np.array([0.6, 1.2, 4.5]))


def _noise(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = np.zeros((256, 256, 3))
    for cells, w in ((8, 1.0), (32, 0.7), (128, 0.5)):
        small = rng.random((cells, cells, 3))
        idx = (np.arange(256) * cells // 256)
        tex += w * small[idx][:, idx]
    return (tex - tex.min()) / (tex.max() - tex.min())


def _lookup(tex: np.ndarray, p: np.ndarray, q: np.ndarray, scale: float) -> np.ndarray:
    u = (p * scale * 256).astype(np.int64) % 256
    v = (q * scale * 256).astype(np.int64) % 256
    return tex[v, u]


def render(K: np.ndarray, cam2world: np.ndarray, size=SIZE, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(H, W, 3)`` uint8 image and ``(H, W)`` z-depth of one camera."""
    W, H = size
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    R, o = cam2world[:3, :3], cam2world[:3, 3]
    d = d_cam @ R.T
    lam_wall = (_WALL_H - _WALL_N @ o) / (d @ _WALL_N)
    lam_wall = np.where(lam_wall > 0, lam_wall, np.inf)
    lo, hi = _BOX
    safe = np.where(np.abs(d) < 1e-12, 1e-12, d)
    t1, t2 = (lo - o) / safe, (hi - o) / safe
    t_near, t_far = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
    lam_box = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
    lam = np.minimum(lam_wall, lam_box)
    X = o + d * lam[..., None]
    tex = _noise(seed)
    wall = _lookup(tex, X[..., 0] + 5, X[..., 1] + 5, 0.25) * np.array([0.9, 0.8, 0.7])
    axis = np.argmin(np.minimum(np.abs(X - lo), np.abs(X - hi)), -1)  # the face the box point lies on
    pq = np.where(axis[..., None] == 0, X[..., [1, 2]], np.where(axis[..., None] == 1, X[..., [0, 2]], X[..., [0, 1]]))
    box = _lookup(tex, pq[..., 0] + 5, pq[..., 1] + 5, 0.6) * np.array([0.6, 0.9, 1.0])
    img = np.where((lam_box < lam_wall)[..., None], box, wall)
    depth = np.where(np.isfinite(lam), lam, 0.0)  # d has z = 1 in the camera: lam is the z-depth
    return (img * 255 + 0.5).clip(0, 255).astype(np.uint8), depth.astype(np.float32)


def render_sequence(folder: Path, n: int = 6, step: float = 0.15, size=SIZE, seed: int = 0):
    """Write ``frame_000.png ...`` into ``folder``; returns ``(paths, K (3, 3), cam2world (n, 4, 4), depths)``."""
    from fmnet.io import write_image

    W, H = size
    K = np.array([[0.9 * W, 0.0, (W - 1) / 2], [0.0, 0.9 * W, (H - 1) / 2], [0.0, 0.0, 1.0]])
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = step * np.arange(n) - 0.3
    folder.mkdir(parents=True, exist_ok=True)
    paths, depths = [], []
    for i in range(n):
        img, depth = render(K, c2w[i], size, seed)
        paths.append(write_image(folder / f"frame_{i:03d}.png", img))
        depths.append(depth)
    return paths, K, c2w, np.stack(depths)
