"""Epipolar regularisation of flow and line-aligned sampling grids.

A source pixel ``x`` has the target epipolar line ``l = F [x, 1] = (e_x, e_y, e_z)``. The regularised point is
the orthogonal projection of ``x + w`` onto ``l``; the sampling grid steps along the line by
``d_par = (e_y, -e_x) / sqrt(e_x^2 + e_y^2)`` and across it by ``d_perp = (e_x, e_y) / sqrt(e_x^2 + e_y^2)``.
"""

from __future__ import annotations

from typing import Tuple

import torch

from ._amp import autocast_geometry
from ._checks import check_batch, check_positive_int, check_same_dtype, check_tensor
from .camera import pixel_grid
from .fundamental import _lines

__all__ = ["regularize_flow", "epipolar_grid", "epipolar_directions"]

_DEGENERATE_EPS = 1e-12


def _degenerate_mask(lines: torch.Tensor, F: torch.Tensor, eps: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(n2, degenerate)`` with ``n2 = e_x^2 + e_y^2`` and degenerate where ``n2 <= (eps |F|)^2``."""
    n2 = lines[:, 0:1] ** 2 + lines[:, 1:2] ** 2
    fn2 = (F.detach() ** 2).sum(dim=(-2, -1)).reshape(-1, 1, 1, 1)
    return n2, n2 <= (eps ** 2) * fn2


def _check_flow_F(flow: torch.Tensor, F: torch.Tensor) -> Tuple[int, int, int]:
    sf = check_tensor(flow, "flow", ("B", 2, "H", "W"))
    sF = check_tensor(F, "F", ("B", 3, 3))
    B = check_batch({"flow": sf["B"], "F": sF["B"]})
    check_same_dtype({"flow": flow, "F": F})
    return B, sf["H"], sf["W"]


@autocast_geometry
def regularize_flow(flow: torch.Tensor, F: torch.Tensor, eps: float = _DEGENERATE_EPS) -> torch.Tensor:
    """Move every target point ``x + w`` onto its epipolar line by orthogonal projection.

    ``x_t' = x_t - (l . [x_t, 1]) / (e_x^2 + e_y^2) (e_x, e_y)`` with ``l = F [x, 1]``; equals kornia's
    ``get_closest_point_on_epipolar_line``. Where the line is degenerate (``e_x^2 + e_y^2 <= (eps |F|_F)^2``:
    ``t = 0`` or ``x`` at the epipole) the flow is returned unchanged, with finite gradients.

    Args:
        flow: ``(B, 2, H, W)`` flow in pixels, source -> target.
        F: ``(B, 3, 3)`` fundamental matrices (a batch of 1 broadcasts).
        eps: relative threshold for degenerate lines.

    Returns:
        ``(B, 2, H, W)`` regularised flow ``w_r`` such that ``x + w_r`` lies on ``F [x, 1]``.
    """
    B, H, W = _check_flow_F(flow, F)
    x = pixel_grid(H, W, device=flow.device, dtype=flow.dtype)
    lines = _lines(F, H, W)
    n2, deg = _degenerate_mask(lines, F, eps)
    pt = x + flow
    dist = lines[:, 0:1] * pt[:, 0:1] + lines[:, 1:2] * pt[:, 1:2] + lines[:, 2:3]
    k = torch.where(deg, torch.zeros_like(n2), dist / torch.where(deg, torch.ones_like(n2), n2))
    return flow - k * lines[:, :2]


@autocast_geometry
def epipolar_directions(F: torch.Tensor, H: int, W: int,
                        eps: float = _DEGENERATE_EPS) -> Tuple[torch.Tensor, torch.Tensor]:
    """Unit directions along and across the epipolar line of every source pixel.

    Args:
        F: ``(B, 3, 3)`` fundamental matrices.
        H: source height.
        W: source width.
        eps: relative threshold for degenerate lines, where the directions fall back to ``d_par = (1, 0)``,
            ``d_perp = (0, 1)`` (a square window), keeping values and gradients finite.

    Returns:
        ``d_par (B, 2, H, W)`` = ``(e_y, -e_x) / n`` and ``d_perp (B, 2, H, W)`` = ``(e_x, e_y) / n``.
    """
    check_tensor(F, "F", ("B", 3, 3))
    lines = _lines(F, H, W)
    n2, deg = _degenerate_mask(lines, F, eps)
    inv = torch.where(deg, torch.ones_like(n2), n2).rsqrt()
    ex, ey = lines[:, 0:1] * inv, lines[:, 1:2] * inv
    one, zero = torch.ones_like(ex), torch.zeros_like(ex)
    d_par = torch.cat([torch.where(deg, one, ey), torch.where(deg, zero, -ex)], 1)
    d_perp = torch.cat([torch.where(deg, zero, ex), torch.where(deg, one, ey)], 1)
    return d_par, d_perp


@autocast_geometry
def epipolar_grid(flow: torch.Tensor, F: torch.Tensor, h_max: int, v_max: int,
                  eps: float = _DEGENERATE_EPS) -> torch.Tensor:
    """Target pixel positions on an epipolar-aligned grid around the regularised flow.

    ``x_t = x + w_r + h d_par + v d_perp`` for ``h in [-h_max, h_max]`` (along the line) and
    ``v in [-v_max, v_max]`` (across it), in unit pixel steps, with ``w_r = regularize_flow(flow, F)``.
    Sample index ``k = (h + h_max) (2 v_max + 1) + (v + v_max)`` (h-major). Degenerate lines fall back to the
    axis directions (see :func:`epipolar_directions`).

    Args:
        flow: ``(B, 2, H, W)`` (upsampled) flow, source -> target, in pixels.
        F: ``(B, 3, 3)`` fundamental matrices (a batch of 1 broadcasts).
        h_max: half range along the line.
        v_max: half range across the line.
        eps: relative threshold for degenerate lines.

    Returns:
        ``(B, (2 h_max + 1)(2 v_max + 1), H, W, 2)`` target pixel coordinates ``(u, v)``.
    """
    B, H, W = _check_flow_F(flow, F)
    check_positive_int(h_max, "h_max")
    check_positive_int(v_max, "v_max")
    w_r = regularize_flow(flow, F, eps)
    d_par, d_perp = epipolar_directions(F, H, W, eps)
    x = pixel_grid(H, W, device=flow.device, dtype=flow.dtype)
    center = (x + w_r).expand(B, 2, H, W)
    hs = torch.arange(-h_max, h_max + 1, device=flow.device, dtype=flow.dtype)
    vs = torch.arange(-v_max, v_max + 1, device=flow.device, dtype=flow.dtype)
    hh, vv = torch.meshgrid(hs, vs, indexing="ij")
    hh, vv = hh.reshape(1, -1, 1, 1, 1), vv.reshape(1, -1, 1, 1, 1)
    pts = center.unsqueeze(1) + hh * d_par.unsqueeze(1) + vv * d_perp.unsqueeze(1)  # (B, D, 2, H, W)
    return pts.permute(0, 1, 3, 4, 2)
