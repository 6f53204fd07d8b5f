"""Mixed precision (``torch.autocast``) at the boundary of fmgeo.

Under an active ``torch.autocast`` (CPU bfloat16, CUDA float16 / bfloat16) the convolutions of a network run in
a low-precision *compute dtype*, so the tensors handed to fmgeo arrive in mixed dtypes (a bf16 flow with float32
intrinsics, say), and autocast would run the matrix products of the geometry itself in bf16 (8 significant
bits: a pixel coordinate of 300 is off by up to 1 px). fmgeo therefore treats autocast like kornia users expect:

- **geometry** (``F``, ``K^-1``, poses, epipolar regularisation, sampling grids, the triangulation layer, rigid
  flow, losses' geometry) is computed with autocast disabled, in float32, or in float64 when any floating
  argument is float64; its outputs have that dtype;
- **features** given to the cost volumes stay in the compute dtype of the caller; they are read at float32 sample
  positions (see :func:`fmgeo.epipolar_cost_volume`) and the costs are returned in the features' dtype.

Outside autocast nothing changes: mixed dtypes raise the documented ``ValueError`` naming the arguments.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Iterable, Optional, TypeVar

import torch

__all__ = ["autocast_device", "geometry_dtype", "autocast_geometry", "to_dtype", "no_autocast"]

_F = TypeVar("_F", bound=Callable[..., Any])


def _tensors(values: Iterable[Any]) -> Iterable[torch.Tensor]:
    for v in values:
        if isinstance(v, torch.Tensor):
            yield v
        elif isinstance(v, (list, tuple)):
            yield from (x for x in v if isinstance(x, torch.Tensor))


def autocast_device(values: Iterable[Any]) -> Optional[str]:
    """The device type (``"cpu"``, ``"cuda"``, ...) of the first tensor in ``values`` when autocast is enabled
    for it, else None."""
    for t in _tensors(values):
        dev = t.device.type
        try:
            return dev if torch.is_autocast_enabled(dev) else None
        except (RuntimeError, TypeError):  # a device type autocast does not know
            return None
    return None


def geometry_dtype(values: Iterable[Any]) -> torch.dtype:
    """float64 when any floating tensor in ``values`` is float64, else float32."""
    for t in _tensors(values):
        if t.dtype == torch.float64:
            return torch.float64
    return torch.float32


def to_dtype(value: Any, dtype: torch.dtype) -> Any:
    """Floating tensors (also inside lists / tuples) cast to ``dtype``; anything else unchanged."""
    if isinstance(value, torch.Tensor):
        return value.to(dtype) if value.is_floating_point() else value
    if isinstance(value, (list, tuple)):
        return type(value)(to_dtype(v, dtype) for v in value)
    return value


def no_autocast(device_type: str) -> torch.autocast:
    """A context that disables autocast for ``device_type``."""
    return torch.autocast(device_type=device_type, enabled=False)


def autocast_geometry(fn: _F) -> _F:
    """Decorator for a geometry function: under autocast, run it in float32 (float64 if given float64) with
    autocast disabled; otherwise call it unchanged (its own dtype checks apply)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        dev = autocast_device(list(args) + list(kwargs.values()))
        if dev is None:
            return fn(*args, **kwargs)
        dtype = geometry_dtype(list(args) + list(kwargs.values()))
        with no_autocast(dev):
            return fn(*(to_dtype(a, dtype) for a in args), **{k: to_dtype(v, dtype) for k, v in kwargs.items()})

    wrapper.__fmgeo_autocast__ = True  # type: ignore[attr-defined]
    return wrapper  # type: ignore[return-value]
