"""Direct (photometric) refinement of the network's own pose from its own depth (a negative result).

For each pair, ``FMD.predict`` (fp32) gives the pose ``(R, t)`` (unit ``t``) and the depth of the source in units of
``|t|``. The refinement then minimises the photometric error of the source's most textured pixels (the ``--points``
largest image gradients among ``FMDResult.valid``) warped into the target with that depth, over the 6-dof pose and
an affine brightness change (``I_t' = e^a I_t + b``): Gauss-Newton with Huber weights (``--huber``, in intensity
units of [0, 1] grey), analytic Jacobians, coarse to fine over ``levels`` of a 2x box pyramid of the images at their
own size, ``iters`` steps per level (DSO-style direct alignment, without optimising the depth). The refined
translation is normalised. Variants: ``L3`` (3 levels, 8 steps, 3,000 points, Huber 0.02), ``L2`` (2 levels),
``rot`` (rotation and brightness only: the translation stays the network's), ``h05`` (Huber 0.05), ``L1it20`` (the
full size only, 20 steps), ``pts10k`` (10,000 points); and ``ba``: a two-view photometric bundle adjustment
(:func:`refine_ba`: the pose, the brightness and one inverse depth per point of 2,000 8-pixel patches, the network's
depth a prior of relative std 0.3; ``ba_p1`` / ``ba_p01``: std 1.0 / 0.1).

Prints per variant the median own rotation / translation error (deg) against the sample's pose label and on how many
pairs the translation error is lower than the network's. The labels are the ground truth on the ``val`` split (the
held-out frames) and the teacher's (the classic pipeline's pose and sweep depth) on the ``train`` split.

Usage::

    OMP_NUM_THREADS=1 python bench/direct_refinement.py --set 7scenes --split train --limit 16   # about 2 minutes
    OMP_NUM_THREADS=1 python bench/direct_refinement.py --set 7scenes --split train --limit 16 --depth true
    OMP_NUM_THREADS=1 python bench/direct_refinement.py --set 7scenes --split val --limit 14 [--depth true]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys

import torch
import torch.nn.functional as F

import fmgeo
import fmnet
from fmnet.data.factory import make_dataset
from fmnet.stats import sign_test_p

REAL = "../shared/data/real"
SIZES = {"7scenes": (640, 480), "hololens": (540, 360), "tum_xyz": (640, 480), "tum_rpy": (640, 480)}
VARIANTS = {"L3": {}, "L2": {"levels": 2}, "rot": {"rot_only": True}, "h05": {"huber": 0.05},
            "L1it20": {"levels": 1, "iters": 20}, "pts10k": {"n_pts": 10000},
            "ba": {"ba": True}, "ba_p1": {"ba": True, "prior_rel": 1.0}, "ba_p01": {"ba": True, "prior_rel": 0.1}}


def _gray(im: torch.Tensor) -> torch.Tensor:
    return (0.299 * im[0] + 0.587 * im[1] + 0.114 * im[2]).double()


def _gradients(im: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    gx, gy = torch.zeros_like(im), torch.zeros_like(im)
    gx[:, 1:-1] = (im[:, 2:] - im[:, :-2]) / 2
    gy[1:-1] = (im[2:] - im[:-2]) / 2
    return gx, gy


def _level(Is: torch.Tensor, It: torch.Tensor, depth: torch.Tensor, valid: torch.Tensor, K: torch.Tensor,
           s: int) -> tuple[torch.Tensor, ...]:
    """The images box-filtered by ``s``, depth and validity subsampled, and ``K`` of that level."""
    Is_l = F.avg_pool2d(Is[None, None], s)[0, 0] if s > 1 else Is
    It_l = F.avg_pool2d(It[None, None], s)[0, 0] if s > 1 else It
    h, w = Is_l.shape
    K_l = K.clone()
    K_l[:2] /= s
    K_l[0, 2], K_l[1, 2] = (K[0, 2] + 0.5) / s - 0.5, (K[1, 2] + 0.5) / s - 0.5
    return Is_l, It_l, depth[::s, ::s][:h, :w], valid[::s, ::s][:h, :w], K_l


def _textured(Is_l: torch.Tensor, D_l: torch.Tensor, V_l: torch.Tensor, n: int, border: int) -> torch.Tensor | None:
    """Flat indices of the ``n`` largest image gradients with a valid depth, ``border`` px from the edges."""
    gx, gy = _gradients(Is_l)
    m = V_l & torch.isfinite(D_l) & (D_l > 0)
    m[:border], m[-border:], m[:, :border], m[:, -border:] = False, False, False, False
    k = min(n, int(m.sum()))
    if k < 50:
        return None
    return torch.where(m, (gx ** 2 + gy ** 2).sqrt(), torch.full_like(gx, -1.0)).flatten().topk(k).indices


def _coarse_to_fine(src: torch.Tensor, tgt: torch.Tensor, depth: torch.Tensor, valid: torch.Tensor, K: torch.Tensor,
                    levels: int):
    """The pyramid levels of a pair, coarsest first: ``(I_src, I_tgt, depth, valid, K)`` of each (float64)."""
    Is, It = _gray(src), _gray(tgt)
    depth, K = depth.double(), K.double()
    for lev in reversed(range(levels)):
        yield _level(Is, It, depth, valid, K, 2 ** lev)

def refine_direct(src: torch.Tensor, tgt: torch.Tensor, K: torch.Tensor, depth: torch.Tensor, valid: torch.Tensor,
                  R: torch.Tensor, t: torch.Tensor, levels: int = 3, iters: int = 8, n_pts: int = 3000,
                  huber: float = 0.02, rot_only: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Refined ``(R (3, 3), t (3,))`` of one pair: images ``(3, H, W)``, ``K (3, 3)``, ``depth``/``valid (H, W)``."""
    R, t, ab = R.double(), t.double(), torch.zeros(2, dtype=torch.float64)
    for Is_l, It_l, D_l, V_l, K_l in _coarse_to_fine(src, tgt, depth, valid, K, levels):
        h, w = Is_l.shape
        idx = _textured(Is_l, D_l, V_l, n_pts, 2)
        if idx is None:
            continue
        v, u = (idx // w).double(), (idx % w).double()
        X = torch.linalg.solve(K_l, torch.stack([u, v, torch.ones_like(u)])) * D_l.flatten()[idx]  # (3, k)
        ref = Is_l.flatten()[idx]
        gxt, gyt = _gradients(It_l)
        stack = torch.stack([It_l, gxt, gyt])[None]
        fx, fy = K_l[0, 0], K_l[1, 1]
        for _ in range(iters):
            Xt = R @ X + t[:, None]
            z = Xt[2].clamp_min(1e-6)
            uv = (K_l @ (Xt / z))[:2]
            grid = torch.stack([uv[0] / (w - 1) * 2 - 1, uv[1] / (h - 1) * 2 - 1], -1)[None, None]
            smp = F.grid_sample(stack, grid, mode="bilinear", padding_mode="border", align_corners=True)[0, :, 0]
            inside = (uv[0] >= 1) & (uv[0] <= w - 2) & (uv[1] >= 1) & (uv[1] <= h - 2) & (Xt[2] > 1e-6)
            ea = torch.exp(ab[0])
            r = ea * smp[0] + ab[1] - ref
            du = torch.stack([fx / z, torch.zeros_like(z), -fx * Xt[0] / z ** 2])
            dv = torch.stack([torch.zeros_like(z), fy / z, -fy * Xt[1] / z ** 2])
            gI = ea * (smp[1][None] * du + smp[2][None] * dv)  # dr/dXt, (3, k)
            # a left increment exp([w]_x): dXt/dw = -[Xt]_x, so dr/dw = Xt x gI
            J = torch.cat([torch.linalg.cross(Xt.T, gI.T), gI.T, (ea * smp[0])[:, None], torch.ones_like(r)[:, None]], 1)
            if rot_only:
                J[:, 3:6] = 0
            wts = torch.where(r.abs() < huber, torch.ones_like(r), huber / r.abs()) * inside
            A = (J * wts[:, None]).T @ J
            A = A + 1e-4 * torch.diag(torch.diagonal(A)) + 1e-9 * torch.eye(8, dtype=torch.float64)
            d = -torch.linalg.solve(A, (J * wts[:, None]).T @ r)
            E = fmgeo.axis_angle_to_matrix(d[:3])
            R, t, ab = E @ R, E @ t + d[3:6], ab + d[6:]
    return R, t / t.norm().clamp_min(1e-12)


PATTERN = torch.tensor([(0, -2), (-1, -1), (1, -1), (-2, 0), (0, 0), (2, 0), (-1, 1), (0, 2)], dtype=torch.float64)

def refine_ba(src: torch.Tensor, tgt: torch.Tensor, K: torch.Tensor, depth: torch.Tensor, valid: torch.Tensor,
              R: torch.Tensor, t: torch.Tensor, levels: int = 3, iters: int = 10, n_pts: int = 2000,
              huber: float = 0.02, prior_rel: float = 0.3, prior_w: float = 1.0,
              lm: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Two-view photometric bundle adjustment: the pose, the brightness and one inverse depth per point (an 8-pixel
    patch, DSO's pattern), the network's depth a prior of relative std ``prior_rel``; Gauss-Newton with the points
    eliminated by the Schur complement."""
    R, t, ab = R.double(), t.double(), torch.zeros(2, dtype=torch.float64)
    for Is_l, It_l, D_l, V_l, K_l in _coarse_to_fine(src, tgt, depth, valid, K, levels):
        h, w = Is_l.shape
        Kinv = torch.linalg.inv(K_l)
        idx = _textured(Is_l, D_l, V_l, n_pts, 4)
        if idx is None:
            continue
        v0, u0 = (idx // w).double(), (idx % w).double()
        rho0 = 1.0 / D_l.flatten()[idx]
        rho = rho0.clone()
        q = torch.stack([u0[:, None] + PATTERN[:, 0], v0[:, None] + PATTERN[:, 1]], -1)  # (k, 8, 2)
        gsrc = torch.stack([q[..., 0] / (w - 1) * 2 - 1, q[..., 1] / (h - 1) * 2 - 1], -1)
        ref = F.grid_sample(Is_l[None, None], gsrc[None], mode="bilinear", align_corners=True)[0, 0]  # (k, 8)
        xbar = torch.einsum("ij,kpj->kpi", Kinv, torch.cat([q, torch.ones_like(q[..., :1])], -1))  # (k, 8, 3)
        gxt, gyt = _gradients(It_l)
        stack = torch.stack([It_l, gxt, gyt])[None]
        fx, fy = K_l[0, 0], K_l[1, 1]
        for _ in range(iters):
            X = xbar / rho[:, None, None]
            RX = torch.einsum("ij,kpj->kpi", R, X)
            Xt = RX + t
            z = Xt[..., 2].clamp_min(1e-6)
            uv = torch.einsum("ij,kpj->kpi", K_l, Xt / z[..., None])[..., :2]
            grid = torch.stack([uv[..., 0] / (w - 1) * 2 - 1, uv[..., 1] / (h - 1) * 2 - 1], -1)[None]
            smp = F.grid_sample(stack, grid, mode="bilinear", padding_mode="border", align_corners=True)[0]  # (3,k,8)
            inside = (uv[..., 0] >= 1) & (uv[..., 0] <= w - 2) & (uv[..., 1] >= 1) & (uv[..., 1] <= h - 2) & (Xt[..., 2] > 1e-6)
            ea = torch.exp(ab[0])
            r = ea * smp[0] + ab[1] - ref  # (k, 8)
            du = torch.stack([fx / z, torch.zeros_like(z), -fx * Xt[..., 0] / z ** 2], -1)
            dv = torch.stack([torch.zeros_like(z), fy / z, -fy * Xt[..., 1] / z ** 2], -1)
            gI = ea * (smp[1][..., None] * du + smp[2][..., None] * dv)  # (k, 8, 3)
            Jp = torch.cat([torch.linalg.cross(Xt, gI, dim=-1), gI, (ea * smp[0])[..., None], torch.ones_like(r)[..., None]], -1)  # (k,8,8)
            Jd = (gI * (-RX / rho[:, None, None])).sum(-1)  # (k, 8)
            wts = torch.where(r.abs() < huber, torch.ones_like(r), huber / r.abs()) * inside
            Hpp = torch.einsum("kpi,kp,kpj->ij", Jp, wts, Jp)
            gp = torch.einsum("kpi,kp,kp->i", Jp, wts, r)
            Hpd = torch.einsum("kpi,kp,kp->ki", Jp, wts, Jd)  # (k, 8)
            # prior: residual c (rho - rho0) / (prior_rel rho0), c = huber (an intensity-sized unit)
            cp = prior_w * huber / (prior_rel * rho0)
            Hdd = (wts * Jd * Jd).sum(1) + cp ** 2
            gd = (wts * Jd * r).sum(1) + cp ** 2 * (rho - rho0)
            Hdd = Hdd * (1 + lm)
            Hpp = Hpp + lm * torch.diag(torch.diagonal(Hpp)) + 1e-9 * torch.eye(8, dtype=torch.float64)
            S = Hpp - torch.einsum("ki,kj->ij", Hpd / Hdd[:, None], Hpd)
            gs = gp - (Hpd * (gd / Hdd)[:, None]).sum(0)
            dp = -torch.linalg.solve(S, gs)
            dd = -(gd + Hpd @ dp) / Hdd
            E = fmgeo.axis_angle_to_matrix(dp[:3])
            R, t, ab = E @ R, E @ t + dp[3:6], ab + dp[6:]
            rho = (rho + dd).clamp_min(1e-3 * rho0)
    return R, t / t.norm().clamp_min(1e-12)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--set", default="7scenes", choices=sorted(SIZES))
    p.add_argument("--split", default="train", choices=("train", "val"))
    p.add_argument("--limit", type=int, default=16)
    p.add_argument("--weights", default=None)
    p.add_argument("--depth", default="network", choices=("network", "true"),
                   help="the depth to warp with: the network's (default) or the sample's depth label divided by its "
                        "pose label's translation norm (the ground truth on the val split; on the train split the "
                        "teacher's sweep depth and pose, where the refinement should reach the teacher's pose: a "
                        "check of the refinement itself)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    model = fmnet.load(args.weights) if args.weights else fmnet.load()
    ds = make_dataset("teacher", REAL, num_views=2, size=SIZES[args.set], split=args.split, only=[args.set],
                      cache_dir="runs/teacher_cache", progress=False)
    rows: dict[str, list[tuple[float, float]]] = {k: [] for k in ("network", *VARIANTS)}
    for i in range(min(args.limit, len(ds))):
        s = ds[i]
        T = s["T_tgt_src"][0].double()

        def err(Rx: torch.Tensor, tx: torch.Tensor) -> tuple[float, float]:
            return (fmgeo.rotation_error_deg(Rx[None].double(), T[None, :3, :3]).item(),
                    fmgeo.translation_error_deg(tx[None].double(), T[None, :3, 3]).item())

        with torch.no_grad():
            r = model.predict(s["source"][None], s["targets"][None], s["K"][None], precision="fp32")
            rows["network"].append(err(r.R[0, 0], r.t[0, 0]))
            depth, valid = r.depth[0, 0], r.valid[0, 0]
            if args.depth == "true":
                depth = s["depth"][0] / T[:3, 3].norm().float()
                valid = s["depth"][0] > 0
            for k, kw in VARIANTS.items():
                kw = dict(kw)
                fn = refine_ba if kw.pop("ba", False) else refine_direct
                rows[k].append(err(*fn(s["source"], s["targets"][0], s["K"], depth, valid,
                                                  r.R[0, 0], r.t[0, 0], **kw)))
        logging.info("pair %d: network %.2f / %.1f deg", i, *rows["network"][-1])
    print(f"\n{args.set} ({args.split} split), {len(rows['network'])} pairs, the {args.depth} depth: own pose, "
          "median (deg)\n")
    print("| variant | rotation | translation | translation lower than the network's on |")
    print("|---|---:|---:|---|")
    base = rows["network"]
    for k, v in rows.items():
        lower = sum(a[1] < b[1] for a, b in zip(v, base))
        vs = "" if k == "network" else f"{lower} of {len(v)} (p = {sign_test_p(lower, len(v)):.2g})"
        print(f"| {k} | {statistics.median(x[0] for x in v):.2f} | {statistics.median(x[1] for x in v):.1f} | {vs} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
