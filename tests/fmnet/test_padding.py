"""Tests of fmnet.padding.InputPadder."""

from __future__ import annotations

import pytest
import torch

from fmnet.padding import InputPadder


class TestInputPadder:
    @pytest.mark.parametrize("shape", [(2, 3, 190, 250), (1, 4, 3, 190, 250)])
    def test_pad_unpad(self, shape):
        x = torch.rand(*shape)
        p = InputPadder(190, 250)
        y = p.pad(x)
        assert y.shape[-2:] == (192, 256) and y.shape[:-2] == x.shape[:-2]
        assert torch.equal(p.unpad(y), x), "unpad(pad(x)) != x"
        assert torch.equal(y[..., 190:, :250], x[..., -1:, :].expand_as(y[..., 190:, :250])), "not replicate"
        assert torch.equal(y[..., :190, 250:], x[..., :, -1:].expand_as(y[..., :190, 250:]))

    def test_no_op_on_multiple(self):
        x = torch.rand(1, 3, 64, 96)
        assert InputPadder(64, 96).pad(x) is x

    def test_bad(self):
        with pytest.raises(ValueError, match="height"):
            InputPadder(0, 10)
        with pytest.raises(ValueError, match="expected size"):
            InputPadder(10, 10).pad(torch.rand(1, 3, 11, 10))
