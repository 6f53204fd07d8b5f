"""fmgeo._ops: vector_norm (the values of torch's norm, zero gradients at the zero vector) and cross."""

import torch

from fmgeo._ops import cross, vector_norm


def test_matches_torch_norm():
    x = torch.randn(2, 3, 7, 9, dtype=torch.float64)
    for dim, keep in ((1, True), (1, False), (-3, False), (-1, True)):
        assert torch.allclose(vector_norm(x, dim, keep), x.norm(dim=dim, keepdim=keep), rtol=1e-12, atol=0)
    assert vector_norm(x.float(), 1).dtype == torch.float32


def test_gradients():
    x = torch.randn(1, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: vector_norm(a, 1, True), (x,))
    z = torch.zeros(1, 3, 2, 2, dtype=torch.float64, requires_grad=True)
    vector_norm(z, 1).sum().backward()
    assert torch.isfinite(z.grad).all() and float(z.grad.abs().max()) == 0.0


def test_cross_matches_torch_and_gradcheck():
    a = torch.randn(2, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    b = torch.randn(2, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.allclose(cross(a, b, 1), torch.linalg.cross(a, b, dim=1), rtol=1e-12, atol=1e-14)
    v = torch.randn(6, 3, dtype=torch.float64)
    w = torch.randn(6, 3, dtype=torch.float64)
    assert torch.allclose(cross(v, w, -1), torch.linalg.cross(v, w, dim=-1), rtol=1e-12, atol=1e-14)
    assert torch.autograd.gradcheck(lambda x, y: cross(x, y, 1), (a, b))
