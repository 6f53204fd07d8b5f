"""A tiny in-memory stand-in for ``fmnet.data`` datasets (random textured planes with exact ground truth).

Only the tests use it: it yields the ``fmnet.data`` sample keys with a fronto-parallel-ish plane scene so depth,
flow and poses are consistent, and it renders 64x64 samples in about a millisecond.
"""

from __future__ import annotations

import math

import torch
from torch.utils.data import Dataset

import fmgeo


class PlaneDataset(Dataset):
    """``length`` samples of a random plane seen by ``num_views`` cameras (source + targets)."""

    def __init__(self, num_views: int = 2, size: tuple[int, int] = (64, 64), length: int = 16, seed: int = 0,
                 has_flow: bool = True) -> None:
        self.num_views, self.size, self.length, self.seed, self.has_flow = num_views, size, length, seed, has_flow

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict:
        W, H = self.size
        g = torch.Generator().manual_seed(self.seed * 100_003 + i)
        f = 0.9 * W
        K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
        n = self.num_views - 1
        depth = (2.0 + torch.rand(1, generator=g) + 0.3 * torch.linspace(0, 1, W)[None].expand(H, W))[None]
        r = (torch.rand(n, 3, generator=g) - 0.5) * math.radians(6)
        t = torch.randn(n, 3, generator=g) * 0.2
        R = fmgeo.axis_angle_to_matrix(r)
        T = fmgeo.pose_from_rt(R, t)
        source = torch.rand(3, H, W, generator=g)
        flows = fmgeo.rigid_flow(depth[None].expand(n, 1, H, W), K[None].expand(n, 3, 3), R, t)
        targets = torch.rand(n, 3, H, W, generator=g)
        return {
            "source": source, "targets": targets, "K": K, "T_tgt_src": T, "depth": depth.float(),
            "flow": flows if self.has_flow else torch.zeros(n, 2, H, W),
            "flow_valid": torch.ones(n, 1, H, W) if self.has_flow else torch.zeros(n, 1, H, W),
            "view_valid": torch.ones(n, dtype=torch.bool), "has_depth": True, "has_flow": self.has_flow,
            "has_pose": True, "name": f"plane{i}",
        }


def make_standin(format: str, path, num_views: int = 2, size=(64, 64), **kw) -> PlaneDataset:
    """Drop-in for ``fmnet.data.make_dataset`` (format and path ignored; ``length``/``seed`` options)."""
    return PlaneDataset(num_views=num_views, size=tuple(size), length=int(kw.get("length", 16)),
                        seed=int(kw.get("seed", 0)))


def patch_build_dataset(monkeypatch=None) -> None:
    """Makes ``fmnet.train.loop`` build :class:`PlaneDataset` instead of ``fmnet.data`` datasets."""
    import fmnet.train.loop as loop

    def build(format, path, num_views, size, options, what="data"):
        return make_standin(format, path, num_views, size, **options)

    if monkeypatch is not None:
        monkeypatch.setattr(loop, "build_dataset", build)
    else:
        loop.build_dataset = build


TINY = {
    "data": {"size": "64x64", "num_workers": 0, "options": {"length": 8}},
    "val": {"samples": 2, "every": 0, "options": {"seed": 5, "length": 2}},
    "optim": {"batch_size": 2},
    "log": {"every": 1, "image_every": 0, "checkpoint_every": 2, "tensorboard": False},
    "stages": [{"name": "flow", "steps": 2}, {"name": "depth", "steps": 2}],
}


def to_toml(d: dict) -> str:
    """A config dict (sections, ``options`` sub-tables, a ``stages`` list) as TOML text."""
    import json

    def value(v):
        return "true" if v is True else "false" if v is False else json.dumps(v)

    lines = [f"{k} = {value(v)}" for k, v in d.items() if not isinstance(v, (dict, list))]
    for name, sec in d.items():
        if isinstance(sec, dict):
            lines.append(f"[{name}]")
            lines += [f"{k} = {value(v)}" for k, v in sec.items() if not isinstance(v, dict)]
            for k, v in sec.items():
                if isinstance(v, dict):
                    lines.append(f"[{name}.{k}]")
                    lines += [f"{kk} = {value(vv)}" for kk, vv in v.items()]
    for stage in d.get("stages", []):
        lines.append("[[stages]]")
        lines += [f"{k} = {value(v)}" for k, v in stage.items()]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # ``python -m tests.fmnet.train.standin train ...`` = ``fmd train`` on stand-in data
    import sys

    import torch

    torch.set_num_threads(1)
    patch_build_dataset()
    from fmnet.cli import main

    sys.exit(main(sys.argv[1:]))
