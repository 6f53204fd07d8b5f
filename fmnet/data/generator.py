"""The synthetic SfM scene generator: a random scene, one source camera and V - 1 targets, rendered with GT.

``SceneGenerator(config).frames(seed)`` gives the rendered views (image, z-depth, camera-to-world pose, K) of one
scene; ``.sample(seed)`` the training sample of the sample contract with GT pose, source depth and flow (with
validity from the view test and the depth test against the rendered target depth). Everything is a function of
the seed: the same seed gives the same scene, cameras and pixels.
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np
import torch

import fmgeo
from fmnet.data.config import GeneratorConfig
from fmnet.data.ground_truth import flow_from_depth
from fmnet.data.raycast import render_views, shadow_map_from_scene
from fmnet.data.sample import sample_from_views
from fmnet.data.scene import Scene, points_inside, sample_scene
from fmnet.data.textures import TextureBank, texture_bank
from fmnet.data.trajectory import intrinsics_from_fov, look_at, target_pose

__all__ = ["SceneFrames", "SceneGenerator", "scene_seed"]


@contextlib.contextmanager
def _one_thread():
    """Run torch single-threaded: the renderer's tensors are small, and two threads on a loaded 2-core machine
    are many times slower than one (spinning intra-op workers); DataLoader workers already use one thread."""
    n = torch.get_num_threads()
    if n != 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if n != 1:
            torch.set_num_threads(n)

logger = logging.getLogger(__name__)
_LOWRES = 8  # downscale of the depth-only renders used to check camera placement


def scene_seed(seed: int, index: int) -> int:
    """Seed of scene ``index`` of a dataset with base ``seed`` (``numpy.random.SeedSequence([seed, index])``)."""
    if index < 0:
        raise ValueError(f"index must be >= 0, got {index}")
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index)]).generate_state(1, np.uint64)[0]
    return int(state) & 0x7FFFFFFFFFFFFFFF  # Python ints: numpy 1.x refuses uint64 & int


@dataclass(frozen=True)
class SceneFrames:
    """Rendered views of one scene (view 0 is the source).

    Attributes:
        images: (V, 3, H, W) RGB in [0, 1].
        depths: (V, 1, H, W) z-depth in metres, 0 where a ray hits nothing (sky).
        K: (3, 3) intrinsics (float64).
        cam2world: (V, 4, 4) camera-to-world poses (float64; OpenCV camera axes, z-up world).
        kind: scene kind.
        motions: motion kind of each target.
        seed: the scene seed.
    """

    images: torch.Tensor
    depths: torch.Tensor
    K: torch.Tensor
    cam2world: torch.Tensor
    kind: str
    motions: Tuple[str, ...]
    seed: int


class SceneGenerator:
    """Random scenes with cameras and ground truth.

    The methods run torch with one intra-op thread (the global setting is restored afterwards): the tensors are
    small and on a shared 2-core machine two threads were 5-10x slower. Parallelise with processes
    (DataLoader workers, ``fmd generate --workers``). Do not call it while other threads of the same process
    run torch work that relies on the thread setting.

    Args:
        config: generator options (defaults: :class:`GeneratorConfig`).
    """

    def __init__(self, config: Optional[GeneratorConfig] = None):
        self.config = GeneratorConfig() if config is None else config
        self.bank: TextureBank = texture_bank(self.config.num_textures, self.config.texture_size,
                                              self.config.texture_seed, self.config.texture_split)

    # camera placement -------------------------------------------------------------------------------------
    def _lowres(self, scene: Scene, K: np.ndarray, poses: np.ndarray) -> Tuple[torch.Tensor, torch.Tensor]:
        w, h = self.config.size
        lw, lh = max(w // _LOWRES, 4), max(h // _LOWRES, 4)
        K_low = fmgeo.scale_intrinsics(torch.tensor(K), lw / w, lh / h)
        _, d = render_views(scene, None, K_low, torch.tensor(poses), (lw, lh), depth_only=True)
        return d, K_low

    def _source(self, rng: np.random.Generator, scene: Scene, K: np.ndarray):
        cfg = self.config
        lo, hi = scene.cam_lo.numpy().astype(float), scene.cam_hi.numpy().astype(float)
        interest = scene.interest.numpy().astype(float)
        dmin, dmax = scene.view_distance
        for _ in range(cfg.max_retries):
            eye = lo + (hi - lo) * rng.random(3)
            if bool(points_inside(scene, torch.tensor(eye[None], dtype=torch.float32), 0.3)[0]):
                continue
            dist = np.linalg.norm(interest - eye, axis=1)
            ok = np.nonzero((dist > dmin) & (dist < dmax))[0]
            if len(ok):
                target = interest[int(rng.choice(ok))] + rng.normal(size=3) * 0.05 * dmin
            else:
                a = rng.uniform(0, 2 * math.pi)
                target = eye + np.array([math.cos(a), math.sin(a), -0.1]) * dmin * 2
            pose = look_at(eye, target, roll=math.radians(rng.uniform(-3, 3)))
            d, K_low = self._lowres(scene, K, pose[None])
            d = d[0, 0]
            valid = d > 0
            if valid.float().mean() < 0.6:
                continue
            med = float(d[valid].median())
            if med < 0.6 or float(torch.quantile(d[valid], 0.05)) < 0.25:
                continue
            h, w = d.shape
            centre = d[h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1]
            focus_dist = float(centre[centre > 0].median()) if (centre > 0).any() else med
            focus = eye + pose[:3, 2] * focus_dist
            return pose, focus, d, K_low
        return None

    def _target(self, rng: np.random.Generator, scene: Scene, K: np.ndarray, source: np.ndarray,
                focus: np.ndarray, d_low: torch.Tensor, K_low: torch.Tensor):
        cfg = self.config
        motion = cfg.motions[int(rng.integers(len(cfg.motions)))]
        dist = float(np.linalg.norm(focus - source[:3, 3]))
        scale = 1.0
        lo, hi = cfg.depth_baseline_ratio
        if hi > 0:  # distance / baseline drawn log-uniformly
            b = dist / math.exp(rng.uniform(math.log(lo), math.log(hi)))
        else:
            b = rng.uniform(*cfg.baseline) * dist
        orbit = rng.uniform(*cfg.orbit_deg)
        roll = rng.uniform(*cfg.roll_deg)
        jitter = rng.uniform(*cfg.rotation_jitter_deg)
        for _ in range(cfg.max_retries):
            pose = target_pose(rng, source, focus, motion, b * scale, orbit * scale, roll * scale, jitter * scale)
            scale *= 0.7
            if pose[2, 3] < 0.25 or bool(points_inside(scene, torch.tensor(pose[None, :3, 3],
                                                                          dtype=torch.float32), 0.25)[0]):
                continue
            T = fmgeo.relative_pose(torch.tensor(source)[None], torch.tensor(pose)[None]).float()
            d_tgt, _ = self._lowres(scene, K, pose[None])
            seen = d_tgt[d_tgt > 0]
            if seen.numel() == 0 or float(torch.quantile(seen, 0.05)) < 0.25:  # sky only, or against a wall
                continue
            _, valid = flow_from_depth(d_low[None, None], K_low[None].float(), T, d_tgt, rel_tol=0.05)
            overlap = float(valid.sum()) / max(float((d_low > 0).sum()), 1.0)
            if overlap >= cfg.min_overlap:
                return pose, motion
        return None

    # public -----------------------------------------------------------------------------------------------
    def frames(self, seed: int) -> SceneFrames:
        """Render one scene.

        Args:
            seed: scene seed (any int >= 0).

        Returns:
            The :class:`SceneFrames` of ``config.num_views`` views.

        Raises:
            RuntimeError: if no valid cameras were found in ``max_retries`` scenes (practically never).
        """
        with _one_thread():
            return self._frames(int(seed))

    def _frames(self, seed: int) -> SceneFrames:
        cfg = self.config
        rng = np.random.default_rng(seed)
        w, h = cfg.size
        for _ in range(cfg.max_retries):
            scene = sample_scene(rng, cfg, self.bank.count)
            K = intrinsics_from_fov(w, h, rng.uniform(*cfg.fov_deg), 1.0 + rng.uniform(*cfg.aspect_jitter),
                                    (rng.uniform(*cfg.principal_jitter), rng.uniform(*cfg.principal_jitter)))
            src = self._source(rng, scene, K)
            if src is None:
                continue
            source, focus, d_low, K_low = src
            poses, motions = [source], []
            for _ in range(cfg.num_views - 1):
                tgt = self._target(rng, scene, K, source, focus, d_low, K_low)
                if tgt is None:
                    break
                poses.append(tgt[0])
                motions.append(tgt[1])
            if len(poses) < cfg.num_views:
                continue
            smap = shadow_map_from_scene(scene, cfg.shadow_map_size) if cfg.shadows else None
            c2w = torch.tensor(np.stack(poses))
            images, depths = render_views(scene, self.bank, torch.tensor(K), c2w, (w, h), smap)
            return SceneFrames(images=images, depths=depths, K=torch.tensor(K), cam2world=c2w, kind=scene.kind,
                               motions=tuple(motions), seed=int(seed))
        raise RuntimeError(f"no valid camera placement found for scene seed {seed} in {cfg.max_retries} tries")

    def sample(self, seed: int, name: Optional[str] = None) -> Dict[str, object]:
        """One training sample (sample contract) with GT pose, source depth and flow.

        Args:
            seed: scene seed.
            name: sample name (default ``synthetic/<kind>/<seed>``).

        Returns:
            The sample dict with ``N = num_views - 1`` targets.
        """
        if self.config.num_views < 2:
            raise ValueError(f"config.num_views must be >= 2 for a sample (source + targets), "
                             f"got {self.config.num_views}")
        with _one_thread():
            fr = self._frames(int(seed))
            return sample_from_views(fr.images, fr.K, fr.cam2world, name or f"synthetic/{fr.kind}/{seed}",
                                     depths=fr.depths, occlusion_tolerance=self.config.occlusion_tolerance)
