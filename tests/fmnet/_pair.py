"""A rendered source/target pair with exact ground truth, for the network tests (real geometry, no data files).

The scene, in the source camera frame: a tilted background plane and a box in front of it, with a smooth
procedural colour texture defined on the 3-D surface points. Each view is ray-cast independently (so occlusions
are real); the ground-truth flow is ``fmgeo.rigid_flow`` of the source depth, made invalid where the target sees
another surface (depth test) or the point leaves the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

import fmgeo

_PLANE_N = torch.tensor([0.15, -0.1, 1.0])
_PLANE_H = 6.0  # n . X = h
_BOX_MIN = torch.tensor([-1.2, -0.6, 3.2])
_BOX_MAX = torch.tensor([0.8, 1.4, 4.4])


@dataclass
class Pair:
    source: torch.Tensor  # (1, 3, H, W)
    targets: torch.Tensor  # (1, N, 3, H, W)
    K: torch.Tensor  # (1, 3, 3)
    T_tgt_src: torch.Tensor  # (1, N, 4, 4)
    depth: torch.Tensor  # (1, 1, H, W)
    flow: torch.Tensor  # (1, N, 2, H, W)
    flow_valid: torch.Tensor  # (1, N, 1, H, W) float


def _ray_cast(origin: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Ray parameter of the first hit; ``dirs (3, P)``, ``origin (3,)`` -> ``(P,)`` (inf where nothing is hit)."""
    n = _PLANE_N.to(dirs.dtype)
    denom = n @ dirs
    lam_plane = (_PLANE_H - n @ origin) / denom
    lam_plane = torch.where(lam_plane > 0, lam_plane, torch.full_like(lam_plane, float("inf")))
    safe = torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    t1 = (_BOX_MIN.to(dirs.dtype)[:, None] - origin[:, None]) / safe
    t2 = (_BOX_MAX.to(dirs.dtype)[:, None] - origin[:, None]) / safe
    t_near = torch.minimum(t1, t2).amax(0)
    t_far = torch.maximum(t1, t2).amin(0)
    hit = (t_near <= t_far) & (t_near > 0)
    lam_box = torch.where(hit, t_near, torch.full_like(t_near, float("inf")))
    return torch.minimum(lam_plane, lam_box)


def _texture(X: torch.Tensor, seed: int, freq: float = 1.0) -> torch.Tensor:
    """Smooth colour texture of 3-D points ``X (3, P)`` -> ``(3, P)`` in [0, 1] (``freq``: its frequencies' factor)."""
    g = torch.Generator().manual_seed(seed)
    freqs = freq * (1.5 + 5.0 * torch.rand(3, 6, 3, generator=g, dtype=X.dtype))
    phases = 6.283 * torch.rand(3, 6, 1, generator=g, dtype=X.dtype)
    val = torch.sin(torch.einsum("cki,ip->ckp", freqs, X) + phases).mean(1)
    return torch.sigmoid(2.5 * val)


def _render(K: torch.Tensor, R: torch.Tensor, t: torch.Tensor, H: int, W: int, seed: int, freq: float = 1.0):
    """Image ``(3, H, W)`` and z-depth ``(1, H, W)`` of the camera ``X_cam = R X_src + t``."""
    pix = fmgeo.pixel_grid(H, W, dtype=K.dtype).reshape(2, -1)
    hom = torch.cat([pix, torch.ones_like(pix[:1])], 0)
    rays_cam = torch.linalg.inv(K) @ hom  # z = 1 in the camera frame
    dirs = R.T @ rays_cam  # in the source frame
    origin = -R.T @ t
    lam = _ray_cast(origin, dirs)
    X = origin[:, None] + lam * dirs
    img = _texture(X, seed, freq).reshape(3, H, W)
    return img, lam.reshape(1, H, W)


def render_pair(H: int = 64, W: int = 64, num_targets: int = 1, seed: int = 0,
                dtype: torch.dtype = torch.float32, texture_freq: float = 1.0) -> Pair:
    """Renders a source and ``num_targets`` targets with GT depth, poses and flow (see the module docstring);
    ``texture_freq`` multiplies the texture's frequencies (more corners)."""
    g = torch.Generator().manual_seed(seed + 1)
    f = 0.9 * W
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    src_img, src_depth = _render(K, torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), H, W,
                                 seed, texture_freq)
    targets, poses, flows, valids = [], [], [], []
    for _ in range(num_targets):
        r = (torch.rand(3, generator=g, dtype=torch.float64) - 0.5) * 0.12
        t = torch.tensor([0.45, 0.08, 0.1], dtype=torch.float64) + 0.15 * torch.randn(3, generator=g,
                                                                                      dtype=torch.float64)
        R = fmgeo.axis_angle_to_matrix(r)
        img, depth_t = _render(K, R, t, H, W, seed, texture_freq)
        flow, valid = fmgeo.rigid_flow(src_depth[None], K[None], R[None], t[None], return_valid=True)
        # Depth test: the point must be the surface the target sees (not occluded) and inside the image.
        pts = fmgeo.pixel_grid(H, W, dtype=torch.float64) + flow
        X_t = R @ (src_depth.reshape(1, -1) * (torch.linalg.inv(K) @ torch.cat(
            [fmgeo.pixel_grid(H, W, dtype=torch.float64).reshape(2, -1), torch.ones(1, H * W,
                                                                                     dtype=torch.float64)], 0))) \
            + t[:, None]
        grid = fmgeo.normalize_pixels(pts.permute(0, 2, 3, 1), H, W)
        seen = torch.nn.functional.grid_sample(depth_t[None], grid, mode="nearest", align_corners=True)
        inside = (grid.abs() <= 1).all(-1, keepdim=True).permute(0, 3, 1, 2)
        visible = (X_t[2].reshape(1, 1, H, W) - seen).abs() < 0.05 * X_t[2].reshape(1, 1, H, W)
        valid = valid & inside & visible
        targets.append(img)
        poses.append(fmgeo.pose_from_rt(R[None], t[None])[0])
        flows.append(flow[0])
        valids.append(valid[0].to(dtype))
    return Pair(source=src_img[None].to(dtype), targets=torch.stack(targets)[None].to(dtype), K=K[None].to(dtype),
                T_tgt_src=torch.stack(poses)[None].to(dtype), depth=src_depth[None].to(dtype),
                flow=torch.stack(flows)[None].to(dtype), flow_valid=torch.stack(valids)[None])


def tiny_config(**overrides) -> "fmnet.FMDConfig":
    """A very narrow FMD config (same structure as the paper's) for fast unit tests."""
    import fmnet

    flow = fmnet.FlowMotionConfig(pyramid_channels=(4, 4, 8, 8, 8), estimator_channels=((8, 8, 8, 4, 4),) * 5,
                                  pose_feature_channels=4, pose_conv_channels=(8, 8, 8), pose_fc_channels=(16,))
    depth = fmnet.DepthConfig(encoder_channels=(8, 8, 8, 8, 8), decoder_channels=(8, 8, 8, 8), feature_channels=4,
                              image_channels=(4, 4, 4, 4))
    return fmnet.FMDConfig(flow=flow, depth=depth, preset="custom", **overrides)


def make_K(B: int, H: int, W: int, f: float | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``(B, 3, 3)`` pinhole intrinsics with the principal point at the image centre."""
    f = f if f is not None else 0.9 * W
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()
