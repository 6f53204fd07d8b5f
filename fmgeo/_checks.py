"""Argument checks for the public boundary of fmgeo.

Every check raises ``ValueError`` whose message names the argument and the problem, so that a wrong call fails
at the boundary with a readable message instead of a NaN or a stack trace from deep inside.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence, Union

import torch

Dim = Union[int, str, None]


def _fmt(shape: Sequence[Dim]) -> str:
    return "(" + ", ".join("*" if d is None else str(d) for d in shape) + ")"


def check_tensor(x: object, name: str, shape: Sequence[Dim], *, finite: bool = True,
                 floating: bool = True) -> Dict[str, int]:
    """Check that ``x`` is a tensor of the given shape and return the sizes bound to named dimensions.

    Args:
        x: the value to check.
        name: the argument name used in error messages.
        shape: expected shape; an int must match exactly, a str (e.g. ``"B"``) binds a size that must be the same
            wherever that name occurs, ``None`` accepts any size. A leading ``"..."`` accepts any number of
            leading dimensions (bound to ``"..."`` as the product of their sizes).
        finite: also require all values to be finite.
        floating: require a floating-point dtype.

    Returns:
        Mapping from dimension names to sizes.

    Raises:
        ValueError: if ``x`` is not a tensor, has the wrong shape, is not floating point or holds non-finite values.
    """
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    dims = list(shape)
    sizes: Dict[str, int] = {}
    actual = list(x.shape)
    if dims and dims[0] == "...":
        dims = dims[1:]
        if x.ndim < len(dims):
            raise ValueError(f"{name} must have shape (..., {_fmt(dims)[1:]}, got {tuple(actual)}")
        lead = actual[: x.ndim - len(dims)]
        actual = actual[x.ndim - len(dims):]
        n = 1
        for s in lead:
            n *= s
        sizes["..."] = n
    elif x.ndim != len(dims):
        raise ValueError(f"{name} must have shape {_fmt(dims)}, got {tuple(x.shape)}")
    for d, s in zip(dims, actual):
        if isinstance(d, int) and d != s:
            raise ValueError(f"{name} must have shape {_fmt(shape)}, got {tuple(x.shape)}")
        if isinstance(d, str):
            if d in sizes and sizes[d] != s:
                raise ValueError(f"{name} must have shape {_fmt(shape)} with equal {d} dims, got {tuple(x.shape)}")
            sizes[d] = s
    if floating and not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if finite and x.numel() > 0 and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    return sizes


def check_batch(names: Dict[str, int], *, allow_one: bool = True) -> int:
    """Check that batch sizes agree and return the common batch size.

    Args:
        names: mapping from argument names to their batch sizes.
        allow_one: whether a batch of 1 broadcasts against any other batch size.

    Returns:
        The common batch size.

    Raises:
        ValueError: naming the arguments whose batch sizes differ.
    """
    names = {k: int(v) for k, v in names.items()}  # sizes of traced shapes (ONNX export) are 0-d tensors
    big = sorted({v for v in names.values() if not (allow_one and v == 1)})
    if len(big) > 1 or (not allow_one and len(set(names.values())) > 1):
        desc = ", ".join(f"{k}: {v}" for k, v in names.items())
        raise ValueError(f"batch sizes do not match ({desc})")
    if big:
        return big[0]
    return max(names.values()) if names else 1


def check_same_dtype(tensors: Dict[str, torch.Tensor]) -> None:
    """Check that all tensors share one floating dtype (mixing would fail deep inside torch).

    Raises:
        ValueError: naming the arguments and their dtypes.
    """
    dtypes = {k: v.dtype for k, v in tensors.items()}
    if len(set(dtypes.values())) > 1:
        desc = ", ".join(f"{k}: {d}" for k, d in dtypes.items())
        raise ValueError(f"arguments must have the same dtype ({desc})")


def check_same_size(a: torch.Tensor, a_name: str, b: torch.Tensor, b_name: str) -> None:
    """Check that two ``(..., H, W)`` tensors have the same spatial size."""
    if a.shape[-2:] != b.shape[-2:]:
        raise ValueError(
            f"{a_name} and {b_name} must have the same spatial size, got {tuple(a.shape[-2:])} and "
            f"{tuple(b.shape[-2:])}"
        )


def check_positive_int(value: object, name: str, *, allow_zero: bool = True) -> int:
    """Check that ``value`` is a non-negative (or positive) int."""
    if torch.jit.is_tracing() and isinstance(value, torch.Tensor) and value.dim() == 0:
        value = int(value)  # a size read from a traced tensor's shape (ONNX export): baked in as a constant
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an int, got {type(value).__name__}")
    if value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value}")
    return value


def check_intrinsics(K: object, name: str = "K", *, batched: Optional[bool] = True) -> torch.Tensor:
    """Check a pinhole intrinsics matrix.

    Args:
        K: intrinsics ``(B, 3, 3)`` (or ``(3, 3)`` when ``batched`` is False, either when None) in pixels.
        name: the argument name used in error messages.
        batched: True requires ``(B, 3, 3)``, False requires ``(3, 3)``, None accepts both.

    Returns:
        ``K`` unchanged.

    Raises:
        ValueError: wrong shape, non-finite values, bottom row not ``[0, 0, 1]``, non-positive focal lengths, or a
            (numerically) singular matrix.
    """
    if batched is None:
        shape: Sequence[Dim] = ("...", 3, 3)
    elif batched:
        shape = ("B", 3, 3)
    else:
        shape = (3, 3)
    check_tensor(K, name, shape)
    assert isinstance(K, torch.Tensor)
    if K.numel() == 0:
        return K
    bottom = K[..., 2, :]
    expected = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)
    if not bool(torch.allclose(bottom, expected.expand_as(bottom), atol=1e-6)):
        raise ValueError(f"{name} must have the bottom row [0, 0, 1], got {bottom.reshape(-1, 3)[0].tolist()}")
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    if not bool(((fx > 0) & (fy > 0)).all()):
        raise ValueError(f"{name} is not invertible: focal lengths must be > 0, got fx={fx.min().item()}, "
                         f"fy={fy.min().item()}")
    det = torch.linalg.det(K.double())
    scale = K[..., :2, :2].double().abs().amax(dim=(-2, -1)) ** 2
    if not bool((det.abs() > 1e-12 * scale).all()):
        raise ValueError(f"{name} is not invertible (determinant {det.abs().min().item():.3g})")
    return K


def check_correspondences(x1: object, x2: object, weights: object, least: int,
                          needs: str = "need") -> None:
    """Check calibrated correspondences ``x1, x2 (B, N, 2)`` (float, same shape, ``N >= least``) and their optional
    ``weights (B, N)``; ``needs`` starts the message of too few points (``"the 8-point solve needs"``).

    Raises:
        ValueError: naming the argument and its shape.
    """
    for name, x in (("x1", x1), ("x2", x2)):
        if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[-1] != 2 or not x.is_floating_point():
            got: object = f"{tuple(x.shape)} {x.dtype}" if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name} must be a (B, N, 2) float tensor of calibrated points, got {got}")
    assert isinstance(x1, torch.Tensor) and isinstance(x2, torch.Tensor)
    if x1.shape != x2.shape:
        raise ValueError(f"x1 and x2 must have the same shape, got {tuple(x1.shape)} and {tuple(x2.shape)}")
    if x1.shape[1] < least:
        raise ValueError(f"{needs} at least {least} correspondences, got N = {x1.shape[1]}")
    if weights is not None and (not isinstance(weights, torch.Tensor) or tuple(weights.shape) != tuple(x1.shape[:2])):
        got = tuple(weights.shape) if isinstance(weights, torch.Tensor) else type(weights).__name__
        raise ValueError(f"weights must be (B, N) = {tuple(x1.shape[:2])}, got {got}")


def check_flow_and_intrinsics(flow: object, K: object) -> tuple[int, int, int]:
    """Check a ``(B, 2, H, W)`` flow and its ``(B, 3, 3)`` intrinsics; return ``(B, H, W)``.

    Raises:
        ValueError: a flow or ``K`` of another shape, or a ``K`` that :func:`check_intrinsics` refuses.
    """
    if not isinstance(flow, torch.Tensor) or flow.dim() != 4 or flow.shape[1] != 2:
        got = tuple(flow.shape) if isinstance(flow, torch.Tensor) else type(flow).__name__
        raise ValueError(f"flow must be (B, 2, H, W), got {got}")
    B, _, H, W = flow.shape
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != (B, 3, 3):
        got = tuple(K.shape) if isinstance(K, torch.Tensor) else type(K).__name__
        raise ValueError(f"K must be (B, 3, 3) = ({B}, 3, 3), got {got}")
    check_intrinsics(K, "K")
    return int(B), int(H), int(W)


def check_rotation(R: object, name: str = "R", shape: Sequence[Dim] = ("B", 3, 3), atol: float = 1e-3) -> None:
    """Check that ``R`` holds rotation matrices (orthonormal, det +1) within ``atol``."""
    check_tensor(R, name, shape)
    assert isinstance(R, torch.Tensor)
    if R.numel() == 0:
        return
    Rd = R.double()
    eye = torch.eye(3, dtype=Rd.dtype, device=Rd.device)
    err = (Rd.transpose(-2, -1) @ Rd - eye).abs().amax()
    det = torch.linalg.det(Rd)
    if err > atol or ((det - 1).abs() > atol).any():
        raise ValueError(f"{name} is not a rotation matrix (|R^T R - I| = {err.item():.3g}, "
                         f"det = {det.reshape(-1)[0].item():.4g})")
