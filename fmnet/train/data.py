"""Training data: datasets from the config, a resumable sample stream, and per-step batch preparation.

The order of samples is a deterministic stream (one seeded permutation per epoch); a run's *data position* is the
number of stream entries consumed, so resuming at position ``p`` yields exactly the batches an uninterrupted run
would have seen. All per-step randomness of a batch (number of views, known poses and their noise, augmentation)
comes from a generator seeded by ``(seed, step)``, so it needs no state of its own.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterator

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from fmgeo import axis_angle_to_matrix
from fmnet.derotation import derotate_images, derotation_homography, flow_through_homography
from fmnet.train.config import AugmentSection, ConfigError, OptimSection, StageConfig

__all__ = [
    "StreamSampler",
    "SizeGroupedBatches",
    "check_data_path",
    "build_dataset",
    "make_loader",
    "step_generator",
    "prepare_batch",
    "augment_images",
    "perturb_pose",
    "derotate_targets",
]


class StreamSampler(Sampler):
    """Infinite, resumable index stream: epoch ``e`` is ``randperm(n)`` seeded by ``seed + e``.

    With ``world`` processes, stream entry ``k`` goes to rank ``k % world``; iteration starts at global entry
    ``start`` (the data position).

    Args:
        n: dataset length (> 0).
        seed: base seed of the permutations.
        start: global stream position to start from.
        rank: this process's rank.
        world: number of processes.
        shuffle: False = the identity order every epoch.
    """

    def __init__(self, n: int, seed: int = 0, start: int = 0, rank: int = 0, world: int = 1,
                 shuffle: bool = True) -> None:
        if n <= 0:
            raise ValueError(f"StreamSampler: n must be > 0, got {n}")
        self.n, self.seed, self.start, self.rank, self.world, self.shuffle = n, seed, start, rank, world, shuffle

    def _epoch(self, e: int) -> list[int]:
        if not self.shuffle:
            return list(range(self.n))
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + e)
        return torch.randperm(self.n, generator=g).tolist()

    def __iter__(self) -> Iterator[int]:
        k = self.start + ((self.rank - self.start) % self.world)
        epoch, perm = -1, []
        while True:
            e, i = divmod(k, self.n)
            if e != epoch:
                epoch, perm = e, self._epoch(e)
            yield perm[i]
            k += self.world


class SizeGroupedBatches(Sampler):
    """Batches of one network size each, from the :class:`StreamSampler` stream of a dataset of mixed sizes.

    The global stream (``StreamSampler(n, seed)``) is read in order and its indices put in one bucket per size; a
    bucket that reaches ``batch_size`` becomes the next global batch. Global batch ``b`` goes to rank
    ``b % world``. Iteration starts at global batch ``start`` (the data position divided by the batch size): the
    stream is replayed from its beginning (index arithmetic only, no sample is loaded), so a resumed run sees the
    batches an uninterrupted one would have seen.

    Args:
        size_of: callable giving the size (any hashable) of a dataset index.
        n: dataset length (> 0).
        batch_size: indices per batch (> 0).
        seed: the stream's seed.
        start: global batch to start from.
        rank: this process's rank.
        world: number of processes.
    """

    def __init__(self, size_of: Any, n: int, batch_size: int, seed: int = 0, start: int = 0, rank: int = 0,
                 world: int = 1) -> None:
        if batch_size <= 0:
            raise ValueError(f"SizeGroupedBatches: batch_size must be > 0, got {batch_size}")
        self.size_of, self.batch_size, self.start, self.rank, self.world = size_of, batch_size, start, rank, world
        self.stream = StreamSampler(n, seed=seed)

    def __iter__(self) -> Iterator[list[int]]:
        buckets: dict[Any, list[int]] = {}
        b = 0
        for i in self.stream:
            bucket = buckets.setdefault(self.size_of(i), [])
            bucket.append(i)
            if len(bucket) < self.batch_size:
                continue
            batch, buckets[self.size_of(i)] = bucket, []
            if b >= self.start and b % self.world == self.rank:
                yield batch
            b += 1


def check_data_path(format: str, path: str, what: str = "data") -> None:
    """Raises FileNotFoundError (naming ``what.path``) when a non-synthetic format lacks an existing path."""
    if format != "synthetic":
        if not path:
            raise FileNotFoundError(f"{what}.path: the {format!r} format needs a dataset path")
        if not Path(path).exists():
            raise FileNotFoundError(f"{what}.path: dataset not found: {path}")


def build_dataset(format: str, path: str, num_views: int, size: tuple[int, int], options: dict[str, Any],
                  what: str = "data") -> Dataset:
    """``fmnet.data.make_dataset`` with a clear error for a missing path.

    Raises:
        FileNotFoundError: a non-synthetic format whose ``path`` does not exist (the message names ``what.path``).
        ConfigError: the dataset is empty.
    """
    check_data_path(format, path, what)
    from fmnet.data import make_dataset

    dataset = make_dataset(format, path or None, num_views=num_views, size=tuple(size), **options)
    if len(dataset) == 0:
        raise ConfigError(f"{what}: the {format!r} dataset at {path or '(generated)'} has no samples with "
                          f"{num_views} views")
    return dataset


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def make_loader(dataset: Dataset, batch_size: int, sampler: Sampler, num_workers: int, seed: int = 0) -> DataLoader:
    """A DataLoader over ``sampler`` (drop-last batches; single-threaded torch in workers); a
    :class:`SizeGroupedBatches` sampler gives whole batches (``batch_size`` is then its own).

    ``seed`` seeds the loader's own generator (worker base seeds), so creating it leaves the global RNG alone.
    """
    if isinstance(sampler, SizeGroupedBatches):
        batching: dict[str, Any] = {"batch_sampler": sampler}
    else:
        batching = {"batch_size": batch_size, "sampler": sampler, "drop_last": True}
    return DataLoader(dataset, num_workers=num_workers, **batching,
                      generator=torch.Generator().manual_seed(seed),
                      worker_init_fn=_worker_init if num_workers > 0 else None,
                      persistent_workers=False, prefetch_factor=2 if num_workers > 0 else None)


def step_generator(seed: int, step: int, rank: int = 0) -> torch.Generator:
    """The generator of all per-step random draws of one process (views, known poses, augmentation)."""
    return torch.Generator().manual_seed((seed * 7_919 + step) * 131 + rank + 17)


def augment_images(images: torch.Tensor, aug: AugmentSection, g: torch.Generator) -> torch.Tensor:
    """Photometric jitter per image: contrast, brightness, gamma and Gaussian noise, clamped to [0, 1].

    Args:
        images: ``(M, 3, H, W)`` in [0, 1].
        aug: the augmentation settings.
        g: random generator.

    Returns:
        ``(M, 3, H, W)`` augmented images.
    """
    if not aug.enabled:
        return images
    m = images.shape[0]

    def uniform(lo: float, hi: float) -> torch.Tensor:
        return (lo + (hi - lo) * torch.rand(m, 1, 1, 1, generator=g)).to(images)

    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    out = (images - mean) * uniform(1 - aug.contrast, 1 + aug.contrast) + mean
    out = out + uniform(-aug.brightness, aug.brightness)
    out = out.clamp(0, 1) ** uniform(1 - aug.gamma, 1 + aug.gamma)
    if aug.noise > 0:
        out = out + aug.noise * torch.randn(out.shape, generator=g).to(images)
    return out.clamp(0, 1)


def _random_rotation(n: int, sigma_deg: float, g: torch.Generator) -> torch.Tensor:
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    angle = torch.randn(n, 1, generator=g, dtype=torch.float64) * math.radians(sigma_deg)
    return axis_angle_to_matrix(axis * angle)


def perturb_pose(T: torch.Tensor, rot_deg: float, trans_deg: float, g: torch.Generator) -> torch.Tensor:
    """Ground-truth poses with noise: a random rotation of std ``rot_deg`` composed onto R, and the translation
    direction turned by a random rotation of std ``trans_deg`` (its length kept).

    Args:
        T: ``(..., 4, 4)`` poses ``T_tgt_src``.
        rot_deg: rotation noise std (degrees).
        trans_deg: translation direction noise std (degrees).
        g: random generator.

    Returns:
        ``(..., 4, 4)`` noisy poses, same dtype.
    """
    flat = T.reshape(-1, 4, 4).to(torch.float64)
    n = flat.shape[0]
    out = flat.clone()
    out[:, :3, :3] = _random_rotation(n, rot_deg, g) @ flat[:, :3, :3]
    out[:, :3, 3] = (_random_rotation(n, trans_deg, g) @ flat[:, :3, 3:4]).squeeze(-1)
    return out.reshape(T.shape).to(T.dtype)


def derotate_targets(targets: torch.Tensor, K: torch.Tensor, T: torch.Tensor, flow: torch.Tensor,
                     flow_valid: torch.Tensor, which: torch.Tensor, R_by: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Targets turned back by a rotation, as a second predict pass sees them, with their labels to match.

    The target of a pair with ``X_t = R X_s + t`` is warped by the infinite homography ``M = K R_by^T K^-1`` (the
    image of a camera at the same place turned by ``R_by^T``; border pixels repeated outside the original view), so
    the pair's pose becomes ``R' = R_by^T R``, ``t' = R_by^T t`` (the same baseline length); a flow ``f`` becomes
    ``M(x + f) - x`` (valid where it was and where it lands inside the image, in front of the turned camera). With
    ``R_by = R`` the pair is a pure translation.

    Args:
        targets: ``(B, N, 3, H, W)`` images.
        K: ``(B, 3, 3)`` intrinsics.
        T: ``(B, N, 4, 4)`` poses ``T_tgt_src``.
        flow: ``(B, N, 2, H, W)`` source -> target flow.
        flow_valid: ``(B, N, 1, H, W)`` its validity.
        which: ``(B, N)`` bool, the targets to warp (the others are returned as they are).
        R_by: ``(B, N, 3, 3)`` the rotation each target is turned back by.

    Returns:
        ``(targets, T, flow, flow_valid, content)``, the first four as given with the chosen targets replaced,
        and ``content (B, N, 1, H, W)`` float: 1 where a target's pixel shows its original view (0 in the repeated
        border of a warped target).
    """
    b, n, _, H, W = targets.shape
    content = torch.ones(b, n, 1, H, W, dtype=targets.dtype, device=targets.device)
    if not bool(which.any()):
        return targets, T, flow, flow_valid, content
    idx = which.nonzero(as_tuple=True)
    Rb = R_by.to(torch.float64)[idx]
    M = derotation_homography(K[idx[0]], Rb)  # (m, 3, 3) target pixel -> turned camera's pixel
    warped, inside = derotate_images(targets[idx], M)
    Tn = T.to(torch.float64)[idx].clone()
    Tn[:, :3, :3] = Rb.transpose(-1, -2) @ Tn[:, :3, :3]
    Tn[:, :3, 3] = (Rb.transpose(-1, -2) @ Tn[:, :3, 3:4]).squeeze(-1)
    fn, front = flow_through_homography(flow[idx].to(torch.float64), M)
    xs = torch.arange(W, dtype=torch.float64, device=fn.device).view(1, 1, W)
    ys = torch.arange(H, dtype=torch.float64, device=fn.device).view(1, H, 1)
    u, v = xs + fn[:, 0], ys + fn[:, 1]
    land = front[:, 0] & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    fn = torch.where(land[:, None], fn, torch.zeros_like(fn))
    targets, T, flow, flow_valid = targets.clone(), T.clone(), flow.clone(), flow_valid.clone()
    targets[idx] = warped
    T[idx] = Tn.to(T.dtype)
    flow[idx] = fn.to(flow.dtype)
    flow_valid[idx] = flow_valid[idx] * land[:, None].to(flow_valid.dtype)
    content[idx] = inside.to(content.dtype)
    return targets, T, flow, flow_valid, content


def prepare_batch(batch: dict[str, Any], stage: StageConfig, optim: OptimSection, aug: AugmentSection,
                  g: torch.Generator, device: torch.device | str = "cpu", train: bool = True) -> dict[str, Any]:
    """Turns a collated dataset batch into the network's inputs and the loss targets of one step.

    Draws the number of targets of the step in ``[stage.min_views - 1, stage.max_views - 1]`` (per sample with
    ``stage.mix_views``, the missing ones masked by ``view_mask``), the known poses (share
    ``optim.known_pose_prob`` of the targets with a ground-truth pose, plus noise) and the augmentation.

    Args:
        batch: collated dataset dict (``source (B,3,H,W)``, ``targets (B,N,3,H,W)``, ``K``, ``T_tgt_src``,
            ``depth``, ``flow``, ``flow_valid``, ``view_valid``, ``has_*``).
        stage: the current stage.
        optim: optimiser section (known-pose settings).
        aug: augmentation section.
        g: the step's generator (:func:`step_generator`).
        device: where the tensors go.
        train: False = no augmentation and no known poses (validation).

    Returns:
        dict with ``source``, ``targets (B,n,3,H,W)``, ``K``, ``T_gt (B,n,4,4)``, ``T_in`` (noisy known poses or
        None), ``pose_known (B,n)`` or None, ``view_mask (B,n)``, ``depth``, ``flow``, ``flow_valid``,
        ``has_depth (B,)``, ``has_flow (B,)``, ``has_pose (B,)``, and with ``optim.derotate_prob > 0`` in training
        ``target_content (B,n,1,H,W)`` (:func:`derotate_targets`; the photometric term's mask).
    """
    src = batch["source"]
    tgts = batch["targets"]
    b, n_avail = tgts.shape[:2]
    lo, hi = stage.min_views - 1, min(stage.max_views - 1, n_avail)
    lo = min(lo, hi)
    if stage.mix_views:
        counts = torch.randint(lo, hi + 1, (b,), generator=g)
        n = int(counts.max())
    else:
        n = int(torch.randint(lo, hi + 1, (1,), generator=g))
        counts = torch.full((b,), n)
    view_valid = batch["view_valid"][:, :n].bool() & (torch.arange(n)[None, :] < counts[:, None])
    out: dict[str, Any] = {
        "K": batch["K"],
        "T_gt": batch["T_tgt_src"][:, :n],
        "depth": batch["depth"],
        "flow": batch["flow"][:, :n],
        "flow_valid": batch["flow_valid"][:, :n] * view_valid[:, :, None, None, None].to(batch["flow_valid"]),
        "view_mask": view_valid,
        "has_depth": torch.as_tensor(batch["has_depth"]).bool().reshape(b),
        "has_flow": torch.as_tensor(batch["has_flow"]).bool().reshape(b),
        "has_pose": torch.as_tensor(batch["has_pose"]).bool().reshape(b),
    }
    images = torch.cat([src[:, None], tgts[:, :n]], dim=1)
    if train:
        shape = images.shape
        images = augment_images(images.reshape(-1, *shape[2:]), aug, g).reshape(shape)
    out["source"], out["targets"] = images[:, 0], images[:, 1:]
    if train and optim.derotate_prob > 0:
        which = (torch.rand(b, n, generator=g) < optim.derotate_prob) & out["has_pose"][:, None] & view_valid
        R_gt = out["T_gt"][..., :3, :3].to(torch.float64)
        R_by = R_gt @ _random_rotation(b * n, optim.derotate_noise_deg, g).reshape(b, n, 3, 3)
        (out["targets"], out["T_gt"], out["flow"], out["flow_valid"],
         out["target_content"]) = derotate_targets(out["targets"], out["K"], out["T_gt"], out["flow"],
                                                   out["flow_valid"], which, R_by)
    out["T_in"], out["pose_known"] = None, None
    if train and optim.known_pose_prob > 0:
        known = (torch.rand(b, n, generator=g) < optim.known_pose_prob) & out["has_pose"][:, None] & view_valid
        noisy = perturb_pose(out["T_gt"], optim.pose_noise_rot_deg, optim.pose_noise_trans_deg, g)
        if bool(known.any()):
            eye = torch.eye(4, dtype=noisy.dtype).expand_as(noisy)
            out["T_in"] = torch.where(known[..., None, None], noisy, eye)
            out["pose_known"] = known
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in out.items()}
