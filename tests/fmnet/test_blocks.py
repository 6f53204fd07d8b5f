"""fmnet.blocks.Conv2d / conv2d_few_outputs: the inference path of few-output convolutions equals the convolution."""

import pytest
import torch
import torch.nn.functional as F

from fmnet.blocks import FEW_OUTPUTS, FEW_OUTPUTS_MIN_INPUTS, Conv2d, conv, conv2d_few_outputs


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("B,C,O,H,W,k", [(1, 7, 2, 9, 13, 3), (3, 5, 1, 6, 4, 3), (2, 4, 8, 5, 7, 1),
                                         (1, 3, 3, 8, 6, 5), (2, 6, 2, 1, 1, 3), (1, 2, 2, 2, 3, 5)])
def test_equals_conv2d(B, C, O, H, W, k, dtype):
    g = torch.Generator().manual_seed(B * 100 + C * 10 + O)
    x = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    w = torch.randn(O, C, k, k, generator=g, dtype=dtype)
    b = torch.randn(O, generator=g, dtype=dtype)
    ref = F.conv2d(x, w, b, padding=k // 2)
    out = conv2d_few_outputs(x, w, b)
    assert out.dtype == dtype and out.shape == ref.shape
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(out, ref, rtol=tol, atol=tol)
    torch.testing.assert_close(conv2d_few_outputs(x, w, None), F.conv2d(x, w, None, padding=k // 2),
                               rtol=tol, atol=tol)


def test_module_uses_it_only_at_inference(monkeypatch):
    torch.manual_seed(0)
    m = Conv2d(FEW_OUTPUTS_MIN_INPUTS, 2, 3, padding=1)
    x = torch.randn(2, FEW_OUTPUTS_MIN_INPUTS, 10, 12)
    ref = F.conv2d(x, m.weight, m.bias, padding=1)
    calls = []
    monkeypatch.setattr("fmnet.blocks.conv2d_few_outputs",
                        lambda *a: calls.append(1) or F.conv2d(a[0], a[1], a[2], padding=1))
    with torch.no_grad():
        torch.testing.assert_close(m(x), ref, rtol=1e-5, atol=1e-5)
    assert calls == [1]
    y = m(x.requires_grad_())
    assert calls == [1]  # autograd: the convolution itself, bit for bit
    assert torch.equal(y, ref)
    y.sum().backward()
    assert x.grad is not None and m.weight.grad is not None


def test_other_convolutions_unchanged():
    """Strided, dilated, wide or unpadded convolutions keep the convolution."""
    torch.manual_seed(1)
    c = FEW_OUTPUTS_MIN_INPUTS
    x = torch.randn(1, c, 9, 9)
    for m in (Conv2d(c, 2, 3, stride=2, padding=1), Conv2d(c, 2, 3, padding=2, dilation=2),
              Conv2d(c, FEW_OUTPUTS + 1, 3, padding=1), Conv2d(c, 2, 3, padding=0), Conv2d(c, 2, 1),
              Conv2d(c - 1, 2, 3, padding=1)):
        xm = x[:, :m.in_channels]
        with torch.no_grad():
            assert torch.equal(m(xm), F.conv2d(xm, m.weight, m.bias, m.stride, m.padding, m.dilation))


def test_state_dict_keys_of_conv_blocks():
    """The block is an nn.Conv2d: the shipped weights' keys and types are unchanged."""
    block = conv(3, 2, 3, 1, None)
    assert isinstance(block[0], torch.nn.Conv2d)
    assert set(block.state_dict()) == {"0.weight", "0.bias"}


def test_autocast_bf16_close_to_conv():
    torch.manual_seed(2)
    m = Conv2d(FEW_OUTPUTS_MIN_INPUTS, 2, 3, padding=1)
    x = torch.randn(1, FEW_OUTPUTS_MIN_INPUTS, 20, 24)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        fast = m(x)
        ref = F.conv2d(x, m.weight, m.bias, padding=1)
    assert fast.dtype == ref.dtype == torch.bfloat16
    exact = F.conv2d(x, m.weight, m.bias, padding=1)
    # both are a bf16 product: compare each with the float32 result at bf16's resolution
    scale = exact.abs().max()
    assert (fast.float() - exact).abs().max() <= 0.02 * scale
    assert (fast.float() - exact).abs().max() <= 2 * (ref.float() - exact).abs().max() + 1e-3 * scale
