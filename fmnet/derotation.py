"""Derotation: a target image turned back by a rotation, and flows carried through that turn.

A camera that turns by ``R_by`` without moving sees its image change by the infinite homography; the target of a
pair with ``X_t = R X_s + t`` warped by ``M = K R_by^T K^-1`` is the image of a camera at the target's place turned
by ``R_by^T``, so the pair's pose becomes ``R' = R_by^T R``, ``t' = R_by^T t`` (the same baseline). With ``R_by`` the
rotation of a first :meth:`fmnet.FMD.predict`, a second pass sees the translation's parallax and the first pass's
rotation error only (``FMD.predict(..., derotate=1)``); in training, targets derotated by their true rotation with
some error teach the network that distribution (``optim.derotate_prob``, :func:`fmnet.train.derotate_targets`).
"""

from __future__ import annotations

import torch
from kornia.geometry.transform import warp_perspective

__all__ = ["derotation_homography", "derotate_images", "flow_through_homography"]


def derotation_homography(K: torch.Tensor, R_by: torch.Tensor) -> torch.Tensor:
    """``M = K R_by^T K^-1``: target pixels -> pixels of the target camera turned back by ``R_by``.

    Args:
        K: ``(B, 3, 3)`` intrinsics.
        R_by: ``(B, 3, 3)`` rotations.

    Returns:
        ``(B, 3, 3)`` homographies in the dtype of ``R_by`` (computed in float64).
    """
    Kd = K.to(torch.float64)
    M = Kd @ R_by.to(torch.float64).transpose(-1, -2) @ torch.linalg.inv(Kd)
    return M.to(R_by.dtype)


def derotate_images(images: torch.Tensor, M: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp images by homographies ``M`` (output pixel ``y`` shows input pixel ``M^-1 y``), border pixels repeated.

    Args:
        images: ``(B, C, H, W)``.
        M: ``(B, 3, 3)`` from :func:`derotation_homography`.

    Returns:
        ``(B, C, H, W)`` warped images (the dtype of ``images``) and ``(B, 1, H, W)`` bool: where the warped image
        shows the input's view (False in the repeated border).
    """
    B, _, H, W = images.shape
    Mf = M.to(torch.float32)
    warped = warp_perspective(images.float(), Mf, (H, W), padding_mode="border").to(images.dtype)
    ones = torch.ones(B, 1, H, W, dtype=torch.float32, device=images.device)
    content = warp_perspective(ones, Mf, (H, W), padding_mode="zeros") > 0.999
    return warped, content


def flow_through_homography(flow: torch.Tensor, M: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The flow to a target warped by ``M``: ``g(x) = M(x + f(x)) - x`` (pixel centres at integer coordinates).

    With ``M`` from :func:`derotation_homography` this carries a flow to the target onto its derotated image; with
    ``M^-1`` a flow to the derotated image back onto the target.

    Args:
        flow: ``(B, 2, H, W)`` source -> target flow in pixels.
        M: ``(B, 3, 3)`` homographies.

    Returns:
        ``(B, 2, H, W)`` flow in the dtype of ``flow`` (computed in float64; 0 where not in front) and
        ``(B, 1, H, W)`` bool: where ``M`` maps ``x + f(x)`` to a point in front (positive homogeneous scale).
    """
    B, _, H, W = flow.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64, device=flow.device),
                            torch.arange(W, dtype=torch.float64, device=flow.device), indexing="ij")
    f = flow.to(torch.float64)
    x = torch.stack([xs + f[:, 0], ys + f[:, 1], torch.ones_like(f[:, 0])], dim=1)  # (B, 3, H, W)
    y = torch.einsum("bij,bjhw->bihw", M.to(torch.float64), x)
    front = y[:, 2] > 1e-9
    z = torch.where(front, y[:, 2], torch.ones_like(y[:, 2]))
    g = torch.stack([y[:, 0] / z - xs, y[:, 1] / z - ys], dim=1)
    g = torch.where(front[:, None], g, torch.zeros_like(g))
    return g.to(flow.dtype), front[:, None]
