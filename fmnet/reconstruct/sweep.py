"""Keyframe depth recomputed by a multi-view plane sweep over the neighbouring keyframes, with the refined poses.

After the bundle adjustment the keyframe poses are good (ATE of millimetres), while the depth of a keyframe's pair
(the pipeline's, from two views) is off in shape; so the depth that is fused is measured again, by geometry: each
keyframe is matched against its ``neighbours`` nearest keyframes on each side by
:func:`baselines.classic.plane_sweep_sgm` (ZNCC over fronto-parallel planes uniform in inverse depth, averaged
over the views that see the pixel, SGM, sub-plane fit; textureless, ambiguous and photo-inconsistent pixels are
left out), at a working resolution of ``max_side`` pixels, in a depth range taken from the pair's depth of the
keyframe (its 10th and 90th percentiles widened by ``near_factor`` and ``far_factor``: the tails hold its
failures). The fusion's consistency filter (:func:`fmnet.reconstruct.fuse_depth_maps`) then keeps the pixels the
other keyframes' sweeps confirm. Measured in docs/reconstruct.md.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

__all__ = ["SweepConfig", "depth_from_sweep", "sweep_keyframes"]

log = logging.getLogger("fmnet.reconstruct")


@dataclass(frozen=True)
class SweepConfig:
    """Options of :func:`depth_from_sweep` (``fmd reconstruct --fuse-depth sweep``).

    Attributes:
        neighbours: keyframes on each side the keyframe is matched against.
        num_planes: planes of the sweep, uniform in inverse depth over the range.
        max_side: the sweep runs on the images downsampled to this long side (pixels; the depth is upsampled back
            to the frames' size, nearest).
        near_factor: the nearest plane is the prior depth's 10th percentile times this.
        far_factor: the farthest plane is the prior depth's 90th percentile times this.
        window: side of the ZNCC window (odd), at the working resolution.
    """

    neighbours: int = 2
    num_planes: int = 64
    max_side: int = 320
    near_factor: float = 0.5
    far_factor: float = 2.0
    window: int = 7

    def __post_init__(self) -> None:
        if self.neighbours < 1:
            raise ValueError(f"sweep: neighbours must be at least 1, got {self.neighbours}")
        if self.num_planes < 3:
            raise ValueError(f"sweep: num_planes must be at least 3, got {self.num_planes}")
        if self.max_side < 16:
            raise ValueError(f"sweep: max_side must be at least 16 pixels, got {self.max_side}")
        if not (0 < self.near_factor <= 1 <= self.far_factor):
            raise ValueError(f"sweep: need 0 < near_factor <= 1 <= far_factor, got {self.near_factor}, "
                             f"{self.far_factor}")
        if self.window < 3 or self.window % 2 == 0:
            raise ValueError(f"sweep: window must be odd and at least 3, got {self.window}")


def _resized(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if (img.shape[1], img.shape[0]) == size:
        return img
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def depth_from_sweep(image: np.ndarray, neighbour_images: list[np.ndarray], K: np.ndarray,
                     T_nbr_from_src: np.ndarray, prior_depth: np.ndarray,
                     config: SweepConfig | None = None) -> np.ndarray:
    """Depth of a keyframe by a plane sweep over its neighbours, in the units of the poses.

    Args:
        image: ``(H, W, 3)`` uint8 keyframe image.
        neighbour_images: ``N`` images ``(H, W, 3)`` uint8 of the neighbouring keyframes.
        K: ``(3, 3)`` intrinsics of the images.
        T_nbr_from_src: ``(N, 4, 4)`` poses mapping the keyframe's camera points into each neighbour's camera.
        prior_depth: ``(H, W)`` a depth of the keyframe in the same units (the network's), 0 = invalid; only its
            10th / 90th percentiles are used, for the sweep's range.
        config: the sweep's options.

    Returns:
        ``(H, W)`` float32 depth, 0 where the sweep is not confident (see
        :func:`baselines.classic.plane_sweep_sgm`).

    Raises:
        ValueError: images of other sizes, poses of the wrong shape or count, no neighbour, a prior with no valid
            pixel, or neighbours that do not move away from the keyframe.
    """
    from baselines.classic import PlaneSweepConfig, plane_sweep_sgm

    config = config or SweepConfig()
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"depth_from_sweep: image must be (H, W, 3), got {image.shape}")
    H, W = image.shape[:2]
    T = np.asarray(T_nbr_from_src, dtype=np.float64)
    if not neighbour_images:
        raise ValueError("depth_from_sweep: no neighbouring keyframe to sweep against")
    if T.shape != (len(neighbour_images), 4, 4):
        raise ValueError(f"depth_from_sweep: T_nbr_from_src must be ({len(neighbour_images)}, 4, 4), got {T.shape}")
    for j, im in enumerate(neighbour_images):
        if np.asarray(im).shape != image.shape:
            raise ValueError(f"depth_from_sweep: neighbour {j} is {np.asarray(im).shape}, the keyframe "
                             f"{image.shape}")
    prior = np.asarray(prior_depth, dtype=np.float64)
    if prior.shape != (H, W):
        raise ValueError(f"depth_from_sweep: prior_depth must be ({H}, {W}), got {prior.shape}")
    valid = prior[np.isfinite(prior) & (prior > 0)]
    if valid.size == 0:
        raise ValueError("depth_from_sweep: the prior depth has no valid pixel to take a depth range from")
    near = float(np.percentile(valid, 10)) * config.near_factor
    far = float(np.percentile(valid, 90)) * config.far_factor
    far = max(far, near * 1.01)
    f = min(1.0, config.max_side / max(H, W))
    w, h = max(16, round(W * f)), max(16, round(H * f))
    sx, sy = w / W, h / H
    Ks = np.asarray(K, dtype=np.float64).copy()
    Ks[0, 0], Ks[0, 1], Ks[1, 1] = Ks[0, 0] * sx, Ks[0, 1] * sx, Ks[1, 1] * sy
    Ks[0, 2], Ks[1, 2] = (Ks[0, 2] + 0.5) * sx - 0.5, (Ks[1, 2] + 0.5) * sy - 0.5
    cfg = PlaneSweepConfig(num_planes=config.num_planes, window=config.window)
    d = plane_sweep_sgm(_resized(image, (w, h)), [_resized(np.asarray(im), (w, h)) for im in neighbour_images], Ks,
                        T[:, :3, :3], T[:, :3, 3], near, far, cfg).numpy()
    if (w, h) != (W, H):
        import cv2

        d = cv2.resize(d, (W, H), interpolation=cv2.INTER_NEAREST)
    log.debug("sweep: %d neighbours, depth %.3g-%.3g, %.0f%% valid", len(neighbour_images), near, far,
              100.0 * float((d > 0).mean()))
    return d.astype(np.float32)


def sweep_keyframes(load_image: Callable[[int], np.ndarray], load_prior: Callable[[int], np.ndarray], K: np.ndarray,
                    cam2world: np.ndarray, config: SweepConfig | None = None, progress: bool = False
                    ) -> Iterator[tuple[int, np.ndarray | None, str]]:
    """:func:`depth_from_sweep` of every keyframe of a sequence against its neighbours in the sequence.

    Args:
        load_image: ``load_image(i) -> (H, W, 3)`` uint8 image of keyframe ``i``; at most ``2 * neighbours + 1``
            are held at a time.
        load_prior: ``load_prior(i) -> (H, W)`` the network's depth of keyframe ``i`` in the units of
            ``cam2world`` (for the range).
        K: ``(3, 3)`` intrinsics.
        cam2world: ``(N, 4, 4)`` keyframe poses (the refined ones).
        config: the sweep's options.
        progress: show a progress bar over the keyframes.

    Yields:
        ``(i, depth (H, W) float32 or None, message)`` per keyframe in order; None (with the reason) where the
        sweep could not run (no valid prior, ...), so the caller can fall back to the network's depth.

    Raises:
        ValueError: ``cam2world`` not ``(N, 4, 4)`` with ``N >= 2``.
    """
    from tqdm import tqdm

    config = config or SweepConfig()
    c2w = np.asarray(cam2world, dtype=np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or len(c2w) < 2:
        raise ValueError(f"sweep_keyframes: cam2world must be (N, 4, 4) with N >= 2, got {c2w.shape}")
    n = len(c2w)
    w2c = np.linalg.inv(c2w)
    images: OrderedDict[int, np.ndarray] = OrderedDict()

    def image(i: int) -> np.ndarray:
        if i not in images:
            images[i] = np.asarray(load_image(i))
            while len(images) > 2 * config.neighbours + 1:
                images.popitem(last=False)
        images.move_to_end(i)
        return images[i]

    for i in tqdm(range(n), desc="plane sweep", unit="keyframe", disable=not progress):
        nb = [j for j in range(max(0, i - config.neighbours), min(n, i + config.neighbours + 1)) if j != i]
        T = np.stack([w2c[j] @ c2w[i] for j in nb])
        try:
            d = depth_from_sweep(image(i), [image(j) for j in nb], K, T, load_prior(i), config)
        except ValueError as exc:
            yield i, None, str(exc)
            continue
        yield i, d, "sweep"
