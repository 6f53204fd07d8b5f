"""Vectorised ray casting of :class:`~fmnet.data.scene.Scene` s: z-depth, textured Lambertian shading, shadows.

Primary rays of a frame share one origin. Each primitive is intersected (ray-box slabs, ray-sphere quadratic)
only with the pixels inside its projected bounding rectangle, and a z-buffer keeps the nearest hit, so the cost
grows with the screen area of the primitives, not with their number times the image size. Ray directions are
``R_c2w K^-1 [u, v, 1]`` (unit z in the camera), so the ray parameter of a hit *is* its z-depth.

Shadows come from a shadow map: an orthographic depth image of the shadow casters seen from the sun, rendered
once per scene, so shadows are identical in every view. Shading is view independent (Lambertian), so all views
of a scene agree photometrically where they see the same surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from fmnet.data.scene import Scene
from fmnet.data.textures import TextureBank

__all__ = ["ShadowMap", "shadow_map_from_scene", "ray_directions", "render_views"]

_EPS = 1e-4
_OTHERS = torch.tensor([[1, 2], [0, 2], [0, 1]])
_UPV = torch.tensor([0.0, 0.0, 1.0])
# the 12 edges of a box whose corner k has signs (bit 2, bit 1, bit 0) = (x, y, z)
_EDGES = np.array([(i, i | b) for b in (1, 2, 4) for i in range(8) if not i & b])
_BIG = 1e30
_GROUND_FAR = 400.0  # the ground plane ends at this ray parameter (sky beyond)


def ray_directions(K: torch.Tensor, cam2world: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """World directions ``R K^-1 [u, v, 1]`` of every pixel (pixel centres at integer coordinates).

    Args:
        K: (3, 3) intrinsics.
        cam2world: (V, 4, 4) camera-to-world poses.
        height, width: image size.

    Returns:
        (V, H, W, 3) directions whose camera z component is 1.
    """
    v, u = torch.meshgrid(torch.arange(height, dtype=K.dtype), torch.arange(width, dtype=K.dtype), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1)  # (H, W, 3)
    cam = pix @ torch.linalg.inv(K).t()
    return torch.einsum("hwj,vij->vhwi", cam, cam2world[:, :3, :3])


def _box_t(o: torch.Tensor, d: torch.Tensor, center: torch.Tensor, rot: torch.Tensor, half: torch.Tensor,
           inside: bool) -> torch.Tensor:
    """Ray parameter of the first hit of one box (``_BIG`` where missed). o, d broadcast to (..., 3)."""
    ol = (o - center) @ rot
    inv = (d @ rot).reciprocal_()  # +-inf for axis-parallel rays: the slab test still works
    t1 = (-half - ol) * inv
    t2 = (half - ol) * inv
    hi = torch.maximum(t1, t2)
    tfar = torch.minimum(torch.minimum(hi[..., 0], hi[..., 1]), hi[..., 2])
    if inside:
        return tfar.masked_fill_(~(tfar > _EPS), _BIG)
    lo = torch.minimum(t1, t2)
    tnear = torch.maximum(torch.maximum(lo[..., 0], lo[..., 1]), lo[..., 2])
    return tnear.masked_fill_(~((tnear <= tfar) & (tnear > _EPS)), _BIG)


def _sphere_t(o: torch.Tensor, d: torch.Tensor, center: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    oc = o - center
    a = (d * d).sum(-1)
    b = (d * oc).sum(-1)
    c = (oc * oc).sum(-1) - radius * radius
    disc = b * b - a * c
    t = (-b - disc.clamp_min(0).sqrt()) / a
    return torch.where((disc > 0) & (t > _EPS), t, torch.full_like(t, _BIG))


def _box_corners(scene: Scene) -> torch.Tensor:
    """(Mb + Ms, 8, 3) world corners of every primitive's bounding box."""
    signs = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                         dtype=scene.box_center.dtype)
    boxes = scene.box_center[:, None] + torch.einsum("mij,mkj->mki", scene.box_rot, signs[None] * scene.box_half[:, None])
    spheres = scene.sph_center[:, None] + signs[None] * scene.sph_radius[:, None, None]
    return torch.cat([boxes, spheres], 0)


def _rect_list(x0, x1, y0, y1, height: int, width: int, skip):
    out = []
    for k in range(len(x0)):
        if skip[k]:
            out.append(None)
            continue
        a, b = max(int(math.floor(x0[k])) - 1, 0), min(int(math.ceil(x1[k])) + 2, width)
        c, d = max(int(math.floor(y0[k])) - 1, 0), min(int(math.ceil(y1[k])) + 2, height)
        out.append((c, d, a, b) if a < b and c < d else None)
    return out


def _rects_ortho(img: torch.Tensor, height: int, width: int):
    """Rectangles (y0, y1, x0, x1) of primitives whose 8 bounding corners project to ``img (M, 8, 2)``."""
    img = img.numpy()
    return _rect_list(img[..., 0].min(1), img[..., 0].max(1), img[..., 1].min(1), img[..., 1].max(1), height, width,
                      np.zeros(len(img), bool))


def _rects_perspective(cam: torch.Tensor, K: torch.Tensor, height: int, width: int, full: torch.Tensor):
    """Pixel rectangles covering each primitive from its bounding corners ``cam (M, 8, 3)`` in camera frame.

    Corners behind the near plane are replaced by the intersections of the box edges with that plane, so a box
    that surrounds or passes the camera still gets a tight rectangle; None where a primitive is behind.
    """
    near = 1e-2
    c = cam.double().numpy()
    za, zb = c[:, _EDGES[:, 0], 2], c[:, _EDGES[:, 1], 2]
    cross = (za > near) != (zb > near)
    t = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
    pts_e = c[:, _EDGES[:, 0]] + t[..., None] * (c[:, _EDGES[:, 1]] - c[:, _EDGES[:, 0]])
    pts = np.concatenate([c, pts_e], 1)
    ok = np.concatenate([c[..., 2] > near, cross], 1)
    z = np.maximum(pts[..., 2], near)
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    u = np.where(ok, fx * pts[..., 0] / z + cx, np.nan)
    v = np.where(ok, fy * pts[..., 1] / z + cy, np.nan)
    skip = ~ok.any(1)
    with np.errstate(all="ignore"):
        x0, x1 = np.nanmin(np.where(skip[:, None], 0, u), 1), np.nanmax(np.where(skip[:, None], 0, u), 1)
        y0, y1 = np.nanmin(np.where(skip[:, None], 0, v), 1), np.nanmax(np.where(skip[:, None], 0, v), 1)
    fullk = full.numpy()
    x0, y0 = np.where(fullk, 0, x0), np.where(fullk, 0, y0)
    x1, y1 = np.where(fullk, width, x1), np.where(fullk, height, y1)
    return _rect_list(x0, x1, y0, y1, height, width, skip & ~fullk)


def _zbuffer(scene: Scene, o: torch.Tensor, dirs: torch.Tensor, rects, casters_only: bool = False):
    """Nearest hit per pixel. o: (3,) or (H, W, 3); dirs: (H, W, 3) or (3,). Returns t (H, W), prim id (H, W)."""
    shape = (dirs if dirs.dim() == 3 else o).shape[:2]
    tbuf = torch.full(shape, _BIG, dtype=dirs.dtype)
    ibuf = torch.full(shape, -1, dtype=torch.long)
    mb = scene.num_boxes
    if scene.ground and not casters_only:
        oz = o[..., 2]
        dz = dirs[..., 2]
        t = -oz / dz
        tbuf = torch.where((dz < 0) & (oz > 0) & (t > _EPS) & (t < _GROUND_FAR), t, tbuf)
        ibuf.masked_fill_(tbuf < _BIG, mb + scene.num_spheres)
    for k, rect in enumerate(rects):
        if rect is None:
            continue
        if casters_only and not bool(scene.box_caster[k] if k < mb else scene.sph_caster[k - mb]):
            continue
        y0, y1, x0, x1 = rect
        dd = dirs[y0:y1, x0:x1] if dirs.dim() == 3 else dirs
        oo = o[y0:y1, x0:x1] if o.dim() == 3 else o
        if k < mb:
            t = _box_t(oo, dd, scene.box_center[k], scene.box_rot[k], scene.box_half[k], bool(scene.box_inside[k]))
        else:
            s = k - mb
            t = _sphere_t(oo, dd, scene.sph_center[s], scene.sph_radius[s])
        tb = tbuf[y0:y1, x0:x1]
        upd = t < tb
        tb.copy_(torch.where(upd, t, tb))
        ibuf[y0:y1, x0:x1].masked_fill_(upd, k)
    return tbuf, ibuf


@dataclass(frozen=True)
class ShadowMap:
    """Orthographic depth of the shadow casters seen from the sun.

    Attributes:
        depth: (S, S) distance from the map plane along the light direction (``_BIG`` where nothing).
        origin: (3,) map plane centre (towards the sun from the scene).
        axes: (3, 3) rows u, v (map axes) and w (light travel direction, ``-sun_dir``).
        texel: texel size in metres.
    """

    depth: torch.Tensor
    origin: torch.Tensor
    axes: torch.Tensor
    texel: float

    def visibility(self, points: torch.Tensor) -> torch.Tensor:
        """Fraction of sun light reaching each point, (P,) in [0, 1].

        The map depth is read bilinearly and the comparison is softened over about one texel, so shadow edges
        are smooth and, being a function of the world point only, identical in every view.
        """
        s = self.depth.shape[0]
        rel = (points - self.origin) @ self.axes.t()  # (P, 3): a, b, distance along w
        grid = (rel[:, :2] / (self.texel * s / 2)).view(1, 1, -1, 2)
        d = F.grid_sample(self.depth[None, None], grid, mode="bilinear", padding_mode="border",
                          align_corners=False).view(-1)
        return ((d - rel[:, 2]) / self.texel + 0.5).clamp_(0, 1)


def shadow_map_from_scene(scene: Scene, size: int) -> ShadowMap:
    """Render the shadow map of a scene over the disc ``scene.shadow_center``, ``scene.shadow_radius``.

    Args:
        scene: the scene.
        size: texels per side.

    Returns:
        The :class:`ShadowMap`.
    """
    w = -scene.sun_dir
    helper = torch.tensor([0.0, 0.0, 1.0]) if abs(float(w[2])) < 0.9 else torch.tensor([1.0, 0.0, 0.0])
    u = torch.linalg.cross(helper, w)
    u = u / u.norm()
    v = torch.linalg.cross(w, u)
    axes = torch.stack([u, v, w])
    radius = scene.shadow_radius
    origin = scene.shadow_center - w * (4 * radius + 100.0)
    texel = 2 * radius / size
    coords = (torch.arange(size, dtype=torch.float32) - size / 2 + 0.5) * texel
    bb, aa = torch.meshgrid(coords, coords, indexing="ij")
    origins = origin + aa[..., None] * u + bb[..., None] * v  # (S, S, 3)
    corners = _box_corners(scene)
    rel = (corners - origin) @ axes.t()
    img = torch.stack([rel[..., 0] / texel + size / 2 - 0.5, rel[..., 1] / texel + size / 2 - 0.5], -1)
    rects = _rects_ortho(img, size, size)
    t, _ = _zbuffer(scene, origins, w, rects, casters_only=True)
    return ShadowMap(depth=t, origin=origin, axes=axes, texel=texel)


def _box_hits(scene: Scene, x: torch.Tensor, k: torch.Tensor):
    """Normal, face coordinates (metres) and face index of points ``x (m, 3)`` on boxes ``k (m,)``."""
    m = x.shape[0]
    bp = scene.box_table.index_select(0, k)
    rot = bp[:, :9].view(m, 3, 3)
    half = bp[:, 12:15]
    dx = x - bp[:, 9:12]
    p = torch.bmm(dx.unsqueeze(1), rot).squeeze(1)  # R^T (x - c)
    axis = (p.abs() / half).argmax(-1)
    side = p.gather(1, axis[:, None]).squeeze(1) > 0
    normal = rot.gather(2, axis.view(m, 1, 1).expand(m, 3, 1)).squeeze(2) * (side.to(x.dtype) * 2 - 1)[:, None]
    others = _OTHERS.index_select(0, axis)
    local = p.gather(1, others) + half.gather(1, others)
    return normal, local, k * 6 + axis * 2 + side.long()


def _shade(scene: Scene, bank: TextureBank, origin: torch.Tensor, dirs: torch.Tensor, inv_norm: torch.Tensor,
           t: torch.Tensor, ids: torch.Tensor, focal: float, smap: Optional[ShadowMap]) -> torch.Tensor:
    """RGB (H, W, 3) of one frame from its z-buffer: hit points are shaded per primitive kind (index subsets)."""
    h, w = t.shape
    n = h * w
    kk = ids.reshape(n)
    rgb = torch.empty(n, 3, dtype=dirs.dtype)
    hit = (kk >= 0).nonzero().squeeze(1)
    sky = (kk < 0).nonzero().squeeze(1)
    dall = dirs.reshape(n, 3)
    if sky.numel():
        ds = dall.index_select(0, sky)
        el = (ds[:, 2] * inv_norm.index_select(0, sky)).clamp(0, 1).sqrt()[:, None]
        rgb.index_copy_(0, sky, scene.sky_horizon + (scene.sky_zenith - scene.sky_horizon) * el)
    m = hit.numel()
    if m == 0:
        return rgb.view(h, w, 3)
    k = kk.index_select(0, hit)
    d = dall.index_select(0, hit)
    tt = t.reshape(n).index_select(0, hit)
    x = torch.addcmul(origin, tt[:, None], d)
    mb, ms = scene.num_boxes, scene.num_spheres
    normal = torch.empty(m, 3, dtype=x.dtype)
    local = torch.empty(m, 2, dtype=x.dtype)
    face = torch.empty(m, dtype=torch.long)
    kinds = [("box", (k < mb).nonzero().squeeze(1))]
    if ms:
        kinds.append(("sphere", ((k >= mb) & (k < mb + ms)).nonzero().squeeze(1)))
    if scene.ground:
        kinds.append(("ground", (k == mb + ms).nonzero().squeeze(1)))
    for kind, sub in kinds:
        if sub.numel() == 0:
            continue
        xs = x.index_select(0, sub)
        if kind == "box":
            nrm, loc, fc = _box_hits(scene, xs, k.index_select(0, sub))
        elif kind == "sphere":
            ks = k.index_select(0, sub) - mb
            r = scene.sph_radius.index_select(0, ks)
            nrm = (xs - scene.sph_center.index_select(0, ks)) / r[:, None]
            phi = torch.atan2(nrm[:, 1], nrm[:, 0]) + math.pi
            theta = torch.acos(nrm[:, 2].clamp(-1, 1))
            loc = torch.stack([phi * r, theta * r], -1)
            fc = ks + 6 * mb
        else:
            nrm = _UPV.expand(sub.numel(), 3)
            loc = xs[:, :2]
            fc = torch.full((sub.numel(),), 6 * mb + ms, dtype=torch.long)
        normal.index_copy_(0, sub, nrm)
        local.index_copy_(0, sub, loc)
        face.index_copy_(0, sub, fc)
    # face the camera
    facing = (normal * d).sum(-1)
    normal = normal * (1.0 - 2.0 * (facing > 0).to(x.dtype))[:, None]
    cos_view = (facing.abs() * inv_norm.index_select(0, hit)).clamp_min(1.0 / 16)
    ft = scene.face_table.index_select(0, face)
    u = ft[:, 0] * local[:, 0] + ft[:, 1] * local[:, 1] + ft[:, 2]
    v = ft[:, 3] * local[:, 0] + ft[:, 4] * local[:, 1] + ft[:, 5]
    lod = torch.log2((tt * ft[:, 6] / (focal * cos_view.sqrt())).clamp_min(1e-6))
    albedo = bank.sample(scene.face_tex.index_select(0, face), torch.stack([u, v], -1), lod) * ft[:, 7:10]
    wv = scene.waves
    mod = torch.sin(torch.mm(x, wv[:, :3].t()).add_(wv[:, 3])).mul_(wv[:, 4]).sum(1).add_(1.0)
    sd = scene.sun_dir
    diffuse = (normal[:, 0] * sd[0] + normal[:, 1] * sd[1] + normal[:, 2] * sd[2]).clamp_min(0)
    if smap is not None:
        diffuse = diffuse * smap.visibility(x + (normal + 1.5 * scene.sun_dir) * smap.texel)
    light = torch.addcmul(scene.ambient, diffuse[:, None], scene.sun_color) * mod[:, None]
    rgb.index_copy_(0, hit, (albedo * light).clamp_(0, 1))
    return rgb.view(h, w, 3)


def render_views(scene: Scene, bank: Optional[TextureBank], K: torch.Tensor, cam2world: torch.Tensor,
                 size: Tuple[int, int], shadow_map: Optional[ShadowMap] = None,
                 depth_only: bool = False) -> Tuple[Optional[torch.Tensor], torch.Tensor]:
    """Render views of a scene.

    Args:
        scene: the scene.
        bank: texture bank the scene's faces index into (unused when ``depth_only``).
        K: (3, 3) intrinsics for ``size``.
        cam2world: (V, 4, 4) camera-to-world poses (OpenCV camera axes).
        size: (W, H).
        shadow_map: optional shadow map (from :func:`shadow_map_from_scene`); ``None`` renders without shadows.
        depth_only: skip shading and return ``None`` images.

    Returns:
        images (V, 3, H, W) RGB in [0, 1] (or None) and depth (V, 1, H, W) z-depth, 0 where a ray hits nothing.
    """
    width, height = int(size[0]), int(size[1])
    K = K.to(torch.float32)
    cam2world = cam2world.to(torch.float32)
    dirs = ray_directions(K, cam2world, height, width)
    corners = _box_corners(scene)
    full = torch.cat([scene.box_inside, torch.zeros(scene.num_spheres, dtype=torch.bool)])
    focal = float(math.sqrt(K[0, 0] * K[1, 1]))
    inv_norm = dirs[0].norm(dim=-1).reciprocal().reshape(-1)  # |R d| = |d|: the same for every view
    depths, images = [], []
    for i in range(cam2world.shape[0]):
        r, o = cam2world[i, :3, :3], cam2world[i, :3, 3]
        cam = (corners - o) @ r  # camera coordinates
        rects = _rects_perspective(cam, K, height, width, full)
        t, ids = _zbuffer(scene, o, dirs[i], rects)
        depths.append(torch.where(ids >= 0, t, torch.zeros_like(t)))
        if not depth_only:
            images.append(_shade(scene, bank, o, dirs[i], inv_norm, t, ids, focal, shadow_map).permute(2, 0, 1))
    depth = torch.stack(depths)[:, None]
    return (torch.stack(images) if images else None), depth
