"""Process groups for ``torchrun`` + DistributedDataParallel: gloo on CPU, nccl on CUDA.

``torchrun --nproc_per_node=K -m fmnet train ...`` sets ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``; without them
training runs in a single process. Each process reads its own share of every global batch (see
``StreamSampler``), gradients are averaged by DDP, and only rank 0 writes logs and checkpoints.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistInfo", "init_distributed", "cleanup_distributed", "broadcast_object"]


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the run.

    Attributes:
        rank: global rank (0 = the process that logs and checkpoints).
        world: number of processes.
        local_rank: rank on this machine (selects the CUDA device).
        device: the device this process trains on.
    """

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def init_distributed(device: str | torch.device | None = None) -> DistInfo:
    """Joins the process group described by the torchrun environment (or returns a single-process DistInfo).

    Args:
        device: ``"cpu"``, ``"cuda"``, ``"cuda:K"`` or None (CUDA if available, else CPU). Under torchrun with
            CUDA, each process takes ``cuda:LOCAL_RANK``.

    Returns:
        The :class:`DistInfo`.

    Raises:
        ValueError: a CUDA device was asked for but none is available.
    """
    dev = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} requested but CUDA is not available")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo(device=dev)
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    if dev.type == "cuda":
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo", rank=rank, world_size=world,
                                timeout=datetime.timedelta(minutes=30))
    return DistInfo(rank=rank, world=world, local_rank=local_rank, device=dev)


def cleanup_distributed() -> None:
    """Leaves the process group if one was joined."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def broadcast_object(obj: object, info: DistInfo) -> object:
    """Rank 0's ``obj`` on every rank (identity in a single process)."""
    if not info.distributed:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]
