"""Tests for fmgeo._checks: the argument checks of the public boundary."""

from __future__ import annotations

import pytest
import torch

import fmgeo
from fmgeo._checks import check_batch, check_tensor

from ._scenes import make_K


class TestCheckTensor:
    def test_binds_named_dims(self):
        assert check_tensor(torch.zeros(2, 3, 4), "x", ("B", 3, "W")) == {"B": 2, "W": 4}
        assert check_tensor(torch.zeros(5, 2, 4, 3), "x", ("...", 4, 3))["..."] == 10

    @pytest.mark.parametrize("x,shape,msg", [
        (torch.zeros(2, 3), ("B", 3, 1), "shape"),
        (torch.zeros(2, 4), ("B", 3), "shape"),
        (torch.zeros(2, 3, 4), ("N", 3, "N"), "equal N"),
        (torch.zeros(1), ("...", 3, 3), "shape"),
        (torch.tensor([float("inf")]), (1,), "non-finite"),
        (3.0, (1,), "torch.Tensor"),
    ])
    def test_rejects(self, x, shape, msg):
        with pytest.raises(ValueError, match=msg) as info:
            check_tensor(x, "flow", shape)
        assert str(info.value).startswith("flow"), f"message does not start with the argument: {info.value}"

    def test_finite_optional(self):
        check_tensor(torch.tensor([float("nan")]), "x", (1,), finite=False)


class TestCheckBatch:
    def test_broadcast_one(self):
        assert check_batch({"a": 1, "b": 4, "c": 4}) == 4
        assert check_batch({"a": 1, "b": 1}) == 1

    def test_mismatch_names_arguments(self):
        with pytest.raises(ValueError, match="a: 2, b: 3"):
            check_batch({"a": 2, "b": 3})
        with pytest.raises(ValueError, match="batch"):
            check_batch({"a": 1, "b": 3}, allow_one=False)


class TestCheckIntrinsics:
    def test_accepts(self):
        K = make_K(10, 10, 5, 5)
        assert fmgeo.check_intrinsics(K) is K
        assert fmgeo.check_intrinsics(K[0], batched=None) is not None

    @pytest.mark.parametrize("K,msg", [
        (torch.zeros(1, 3, 3), "bottom row|invertible"),
        (torch.tensor([[[1.0, 0, 0], [0, 1, 0], [0, 0, 0]]]), "bottom row"),
        (torch.tensor([[[0.0, 0, 1], [0, 1, 1], [0, 0, 1]]]), "invertible"),
        (torch.tensor([[[float("nan"), 0, 1], [0, 1, 1], [0, 0, 1]]]), "non-finite"),
        (torch.eye(3), "shape"),
        (torch.eye(3)[None].int(), "floating"),
        ([[1, 0, 0], [0, 1, 0], [0, 0, 1]], "torch.Tensor"),
    ])
    def test_rejects(self, K, msg):
        with pytest.raises(ValueError, match=msg) as info:
            fmgeo.check_intrinsics(K, name="K_tgt")
        assert "K_tgt" in str(info.value), f"message does not name the argument: {info.value}"
