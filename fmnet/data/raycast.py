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

import torch
import torch.nn.functional as F

from fmnet.data.scene import Scene
from fmnet.data.textures import TextureBank

__all__ = ["ShadowMap", "shadow_map_from_scene", "ray_directions", "render_views"]

_EPS = 1e-4
_OTHERS = torch.tensor([[1, 2], [0, 2], [0, 1]])
_UPV = torch.tensor([0.0, 0.0, 1.0])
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
    tfar = torch.maximum(t1, t2).amin(-1)
    if inside:
        return tfar.masked_fill_(~(tfar > _EPS), _BIG)
    tnear = torch.minimum(t1, t2).amax(-1)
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


def _rects(corners_img: torch.Tensor, depth: torch.Tensor, height: int, width: int, full: torch.Tensor):
    """Pixel rectangles (y0, y1, x0, x1) covering each primitive; None where it is entirely behind."""
    out = []
    for k in range(corners_img.shape[0]):
        z = depth[k]
        if full[k] or ((z <= 1e-3).any() and (z > 1e-3).any()):
            out.append((0, height, 0, width))
            continue
        if (z <= 1e-3).all():
            out.append(None)
            continue
        x0 = int(math.floor(float(corners_img[k, :, 0].min()))) - 1
        x1 = int(math.ceil(float(corners_img[k, :, 0].max()))) + 2
        y0 = int(math.floor(float(corners_img[k, :, 1].min()))) - 1
        y1 = int(math.ceil(float(corners_img[k, :, 1].max()))) + 2
        x0, x1, y0, y1 = max(x0, 0), min(x1, width), max(y0, 0), min(y1, height)
        out.append((y0, y1, x0, x1) if x0 < x1 and y0 < y1 else None)
    return out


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
    full = torch.zeros(corners.shape[0], dtype=torch.bool)
    rects = _rects(img, rel[..., 2], size, size, full)
    t, _ = _zbuffer(scene, origins, w, rects, casters_only=True)
    return ShadowMap(depth=t, origin=origin, axes=axes, texel=texel)


def _shade(scene: Scene, bank: TextureBank, origin: torch.Tensor, dirs: torch.Tensor, inv_norm: torch.Tensor,
           t: torch.Tensor, ids: torch.Tensor, focal: float, smap: Optional[ShadowMap]) -> torch.Tensor:
    """RGB (H, W, 3) of one frame from its z-buffer (computed for every pixel, sky blended in at the end)."""
    h, w = t.shape
    n = h * w
    d = dirs.reshape(n, 3)
    kk = ids.reshape(n)
    sky = kk < 0
    tt = t.reshape(n).masked_fill(sky, 1.0)
    x = torch.addcmul(origin, tt[:, None], d)
    mb, ms = scene.num_boxes, scene.num_spheres
    # boxes (computed for all pixels, replaced below where another primitive was hit)
    bp = scene.box_table.index_select(0, kk.clamp(0, mb - 1))
    rot = bp[:, :9].view(n, 3, 3)
    half = bp[:, 12:15]
    p = torch.bmm((x - bp[:, 9:12]).unsqueeze(1), rot).squeeze(1)
    axis = (p.abs() / half).argmax(-1)
    side = p.gather(1, axis[:, None]).squeeze(1) > 0
    onehot = torch.nn.functional.one_hot(axis, 3).to(x.dtype) * (side.to(x.dtype) * 2 - 1)[:, None]
    normal = torch.bmm(rot, onehot.unsqueeze(2)).squeeze(2)
    others = _OTHERS.index_select(0, axis)
    local = p.gather(1, others) + half.gather(1, others)
    face = kk.clamp(0, mb - 1) * 6 + axis * 2 + side.long()
    if ms:
        isph = (kk >= mb) & (kk < mb + ms)
        ks = (kk - mb).clamp(0, ms - 1)
        c = scene.sph_center.index_select(0, ks)
        r = scene.sph_radius.index_select(0, ks)
        nrm = (x - c) / r[:, None]
        phi = torch.atan2(nrm[:, 1], nrm[:, 0]) + math.pi
        theta = torch.acos(nrm[:, 2].clamp(-1, 1))
        normal = torch.where(isph[:, None], nrm, normal)
        local = torch.where(isph[:, None], torch.stack([phi * r, theta * r], -1), local)
        face = torch.where(isph, 6 * mb + ks, face)
    if scene.ground:
        isg = kk == mb + ms
        normal = torch.where(isg[:, None], _UPV, normal)
        local = torch.where(isg[:, None], x[:, :2], local)
        face = face.masked_fill(isg, 6 * mb + ms)
    # face the camera
    facing = (normal * d).sum(-1)
    normal = torch.where((facing > 0)[:, None], -normal, normal)
    cos_view = (facing.abs() * inv_norm).clamp_min(1.0 / 16)
    ft = scene.face_table.index_select(0, face)
    u = ft[:, 0] * local[:, 0] + ft[:, 1] * local[:, 1] + ft[:, 2]
    v = ft[:, 3] * local[:, 0] + ft[:, 4] * local[:, 1] + ft[:, 5]
    lod = torch.log2((tt * ft[:, 6] / (focal * cos_view.sqrt())).clamp_min(1e-6))
    albedo = bank.sample(scene.face_tex.index_select(0, face), torch.stack([u, v], -1), lod) * ft[:, 7:10]
    wv = scene.waves
    mod = torch.sin(x @ wv[:, :3].t() + wv[:, 3]) @ wv[:, 4] + 1.0
    diffuse = (normal @ scene.sun_dir).clamp_min(0)
    if smap is not None:
        diffuse = diffuse * smap.visibility(x + (normal + 1.5 * scene.sun_dir) * smap.texel)
    light = torch.addcmul(scene.ambient, diffuse[:, None], scene.sun_color) * mod[:, None]
    rgb = albedo * light
    if sky.any():
        el = (d[:, 2] * inv_norm).clamp(0, 1).sqrt()[:, None]
        rgb = torch.where(sky[:, None], scene.sky_horizon + (scene.sky_zenith - scene.sky_horizon) * el, rgb)
    return rgb.clamp_(0, 1).view(h, w, 3)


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
        z = cam[..., 2]
        img = cam[..., :2] / z.clamp_min(1e-6)[..., None] * torch.stack([K[0, 0], K[1, 1]]) + torch.stack([K[0, 2], K[1, 2]])
        rects = _rects(img, z, height, width, full)
        t, ids = _zbuffer(scene, o, dirs[i], rects)
        depths.append(torch.where(ids >= 0, t, torch.zeros_like(t)))
        if not depth_only:
            images.append(_shade(scene, bank, o, dirs[i], inv_norm, t, ids, focal, shadow_map).permute(2, 0, 1))
    depth = torch.stack(depths)[:, None]
    return (torch.stack(images) if images else None), depth
