"""``FMD.predict`` twice: the pose from corner tracks (``pose_refine="tracks"``), then the networks again along that
pose given as known (flow along its epipolar lines, depth with it), as ``fmd-classic`` does with the classic poses.
An evaluation method for ``fmd eval --method tracks_second_pass:SecondPass`` (``PYTHONPATH=bench``; the weights in
``$FMD_WEIGHTS``, default the shipped file). Measures whether the depth gains from the better pose (2x the time).
"""

from __future__ import annotations

import os

import torch

import fmnet
from fmnet.evaluate import FMDMethod


class _TrackPoses:
    """A pose method: predict's default poses (corner tracks) of the same model."""

    def __init__(self, model: fmnet.FMD) -> None:
        self.model = model

    def __call__(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor) -> dict:
        res = self.model.predict(source[None], targets[None], K[None], pose_refine="tracks")
        return {"R": res.R[0], "t": res.t[0], "failed": False, "info": {}}


class SecondPass(FMDMethod):
    def __init__(self) -> None:
        model = fmnet.load(os.environ.get("FMD_WEIGHTS") or None)
        super().__init__(model, pose_method=_TrackPoses(model))
