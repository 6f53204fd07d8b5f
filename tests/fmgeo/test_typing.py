"""The static types of fmgeo's API as a user's code sees them (fmgeo ships ``py.typed``).

``make test`` type-checks this file together with fmgeo (``python -m mypy``, strict, ``[tool.mypy]`` in
pyproject.toml): each ``assert_type`` fails that run when an overload is missing or gives the wrong type (without
them ``rigid_flow`` returned ``Tensor | tuple[Tensor, Tensor]``, ``triangulate_depth`` and ``pose_from_flow`` ``Any``).
pytest runs the same calls and checks that the values have the types the overloads promise.
"""

from __future__ import annotations

from typing import assert_type

import torch

import fmgeo


def _scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    depth = torch.full((1, 1, 6, 8), 2.0, dtype=torch.float64)
    K = torch.tensor([[[8.0, 0.0, 3.5], [0.0, 8.0, 2.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64)[None]
    t = torch.tensor([[0.2, 0.0, 0.0]], dtype=torch.float64)
    return depth, K, R, t


def test_rigid_flow_overloads() -> None:
    depth, K, R, t = _scene()
    flow = fmgeo.rigid_flow(depth, K, R, t)
    assert_type(flow, torch.Tensor)
    assert isinstance(flow, torch.Tensor) and flow.shape == (1, 2, 6, 8)
    pair = fmgeo.rigid_flow(depth, K, R, t, return_valid=True)
    assert_type(pair, tuple[torch.Tensor, torch.Tensor])
    assert isinstance(pair, tuple) and len(pair) == 2 and pair[1].dtype == torch.bool
    positional = fmgeo.rigid_flow(depth, K, R, t, True)
    assert_type(positional, tuple[torch.Tensor, torch.Tensor])
    flag: bool = bool(torch.rand(()) < 2)  # a flag known only at run time
    either = fmgeo.rigid_flow(depth, K, R, t, return_valid=flag)
    assert_type(either, torch.Tensor | tuple[torch.Tensor, torch.Tensor])


def test_triangulate_depth_overloads() -> None:
    depth, K, R, t = _scene()
    flow = fmgeo.rigid_flow(depth, K, R, t)
    two = fmgeo.triangulate_depth(flow, K, R, t)
    assert_type(two, tuple[torch.Tensor, torch.Tensor])
    assert len(two) == 2 and torch.allclose(two[0][two[1]], depth[two[1]])
    three = fmgeo.triangulate_depth(flow, K, R, t, return_parallax=True)
    assert_type(three, tuple[torch.Tensor, torch.Tensor, torch.Tensor])
    assert len(three) == 3 and three[2].shape == depth.shape
    positional = fmgeo.triangulate_depth(flow, K, R, t, 1.0, True)
    assert_type(positional, tuple[torch.Tensor, torch.Tensor, torch.Tensor])
    assert len(positional) == 3


def test_pose_from_flow_overloads() -> None:
    depth, K, R, t = _scene()
    depth = depth + torch.rand_like(depth)  # not a plane
    flow = fmgeo.rigid_flow(depth, K, R, t)
    pose = fmgeo.pose_from_flow(flow, K)
    assert_type(pose, tuple[torch.Tensor, torch.Tensor])
    assert len(pose) == 2 and pose[0].shape == (1, 3, 3)
    with_degeneracy = fmgeo.pose_from_flow(flow, K, return_degeneracy=True)
    assert_type(with_degeneracy, tuple[torch.Tensor, torch.Tensor, fmgeo.TwoViewDegeneracy])
    assert isinstance(with_degeneracy[2], fmgeo.TwoViewDegeneracy)
