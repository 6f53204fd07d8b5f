"""Static 3D scenes of the generator: oriented boxes and spheres with textured faces and a sun.

A :class:`Scene` is a set of tensors (so the renderer works on all primitives at once). ``sample_scene`` draws
rooms (a box seen from inside, with furniture), streets (ground, building blocks, cars, poles) or fields of
primitives (ground, scattered boxes and spheres, background walls). World frame: z up, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
import torch

from fmnet.data.config import GeneratorConfig

__all__ = ["Scene", "sample_scene", "rotation_z", "points_inside"]


@dataclass(frozen=True)
class Scene:
    """A static scene (all float32 tensors; Mb boxes, Ms spheres, an optional ground plane z = 0, and
    F = 6 Mb + Ms (+ 1) textured faces).

    Attributes:
        kind: ``room``, ``street`` or ``field``.
        box_center: (Mb, 3) box centres.
        box_rot: (Mb, 3, 3) box-to-world rotations (columns are the box axes).
        box_half: (Mb, 3) half extents along the box axes.
        box_inside: (Mb,) bool, the box is seen from inside (a room shell).
        box_caster: (Mb,) bool, the box casts shadows.
        sph_center: (Ms, 3); sph_radius: (Ms,); sph_caster: (Ms,) bool.
        ground: the scene has the ground plane z = 0 (primitive id ``Mb + Ms``, face ``6 Mb + Ms``).
        box_table: (Mb, 15) packed box rotation (9, row-major), centre (3), half extents (3).
        face_tex: (F,) long texture tile per face (box b face 2a+s is ``6b + 2a + s``; sphere s is ``6Mb + s``).
        face_affine: (F, 2, 3) map from face coordinates in metres ``[p, q, 1]`` to texture coordinates.
        face_density: (F,) texels per metre (selects the mip level).
        face_tint: (F, 3) colour multiplier.
        face_table: (F, 10) packed affine (6), density (1), tint (3).
        waves: (Kw, 5) world-space colour modulation: wave vector (3), phase, amplitude.
        sun_dir: (3,) unit vector towards the sun; sun_color: (3,); ambient: (3,).
        sky_horizon, sky_zenith: (3,) sky colours (rays that hit nothing).
        shadow_center: (3,), shadow_radius: float: region covered by the shadow map.
        cam_lo, cam_hi: (3,) box from which camera positions are drawn.
        interest: (Q, 3) points cameras look at.
        view_distance: (min, max) distance from a camera to the point it looks at.
    """

    kind: str
    box_center: torch.Tensor
    box_rot: torch.Tensor
    box_half: torch.Tensor
    box_inside: torch.Tensor
    box_caster: torch.Tensor
    sph_center: torch.Tensor
    sph_radius: torch.Tensor
    sph_caster: torch.Tensor
    ground: bool
    box_table: torch.Tensor
    face_tex: torch.Tensor
    face_affine: torch.Tensor
    face_density: torch.Tensor
    face_tint: torch.Tensor
    face_table: torch.Tensor
    waves: torch.Tensor
    sun_dir: torch.Tensor
    sun_color: torch.Tensor
    ambient: torch.Tensor
    sky_horizon: torch.Tensor
    sky_zenith: torch.Tensor
    shadow_center: torch.Tensor
    shadow_radius: float
    cam_lo: torch.Tensor
    cam_hi: torch.Tensor
    interest: torch.Tensor
    view_distance: Tuple[float, float]

    @property
    def num_boxes(self) -> int:
        return int(self.box_center.shape[0])

    @property
    def num_spheres(self) -> int:
        return int(self.sph_center.shape[0])


def rotation_z(yaw: float) -> np.ndarray:
    """Rotation about the world z axis by ``yaw`` radians, (3, 3)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _random_rotation(rng: np.random.Generator, max_tilt: float) -> np.ndarray:
    """Random yaw with a tilt of up to ``max_tilt`` radians about a random horizontal axis."""
    r = rotation_z(rng.uniform(0, 2 * math.pi))
    if max_tilt > 0:
        axis = np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a), 0.0])
        ang = rng.uniform(-max_tilt, max_tilt)
        kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        r = (np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx) @ r
    return r


def points_inside(scene: Scene, points: torch.Tensor, margin: float) -> torch.Tensor:
    """Which points lie inside a solid primitive (grown by ``margin``) or outside a room shell (shrunk by it).

    Args:
        scene: the scene.
        points: (P, 3) world points.
        margin: clearance in metres.

    Returns:
        (P,) bool.
    """
    p = points.to(scene.box_center.dtype)
    local = torch.einsum("mji,pmj->pmi", scene.box_rot, p[:, None, :] - scene.box_center[None])
    a = local.abs()
    inside_grown = (a <= scene.box_half[None] + margin).all(-1)
    inside_shrunk = (a <= scene.box_half[None] - margin).all(-1)
    solid = ~scene.box_inside[None]
    bad = (inside_grown & solid).any(-1) | (~inside_shrunk & ~solid).any(-1)
    if scene.ground:
        bad = bad | (p[:, 2] <= margin)
    if scene.num_spheres:
        d = (p[:, None, :] - scene.sph_center[None]).norm(dim=-1)
        bad = bad | (d <= scene.sph_radius[None] + margin).any(-1)
    return bad


class _Builder:
    """Collects primitives and their face textures while a scene is drawn."""

    def __init__(self, rng: np.random.Generator, config: GeneratorConfig, num_textures: int, texels: int):
        self.rng = rng
        self.config = config
        self.num_textures = num_textures
        self.texels = texels
        self.boxes: List[Tuple[np.ndarray, np.ndarray, np.ndarray, bool, bool]] = []
        self.spheres: List[Tuple[np.ndarray, float, bool]] = []
        self.box_faces: List[Tuple[int, np.ndarray, float, np.ndarray]] = []
        self.sph_faces: List[Tuple[int, np.ndarray, float, np.ndarray]] = []
        self.interest: List[np.ndarray] = []
        self.ground_face: Optional[Tuple[int, np.ndarray, float, np.ndarray]] = None

    def _tint(self) -> np.ndarray:
        return self.rng.uniform(0.7, 1.15, 3) * self.rng.uniform(0.8, 1.1)

    def _face(self, tex: int, extent: float) -> Tuple[int, np.ndarray, float, np.ndarray]:
        lo, hi = self.config.texture_tile_m
        tile_m = self.rng.uniform(lo, hi) * (1.0 + 0.6 * math.log1p(max(extent, 0.0) / 4.0))
        ang = self.rng.uniform(0, 2 * math.pi)
        c, s = math.cos(ang) / tile_m, math.sin(ang) / tile_m
        aff = np.array([[c, -s, self.rng.random()], [s, c, self.rng.random()]])
        return tex, aff, self.texels / tile_m, self._tint()

    def box(self, center, half, rot=None, inside=False, caster=True, interest=True) -> None:
        center = np.asarray(center, float)
        half = np.asarray(half, float)
        rot = np.eye(3) if rot is None else rot
        self.boxes.append((center, rot, half, inside, caster))
        main = int(self.rng.integers(self.num_textures))
        for axis in range(3):
            others = [i for i in range(3) if i != axis]
            extent = 2 * float(max(half[others]))
            for _side in range(2):
                tex = main if self.rng.random() < 0.6 else int(self.rng.integers(self.num_textures))
                self.box_faces.append(self._face(tex, extent))
        if interest:
            self.interest.append(center)

    def sphere(self, center, radius: float, caster=True) -> None:
        center = np.asarray(center, float)
        self.spheres.append((center, float(radius), caster))
        lo, hi = self.config.texture_tile_m
        tile_m = self.rng.uniform(lo, hi) * 0.5
        rep_u = max(1, int(round(2 * math.pi * radius / tile_m)))
        rep_v = max(1, int(round(math.pi * radius / tile_m)))
        aff = np.array([[rep_u / (2 * math.pi * radius), 0.0, self.rng.random()],
                        [0.0, rep_v / (math.pi * radius), self.rng.random()]])
        density = self.texels * rep_u / (2 * math.pi * radius)
        self.sph_faces.append((int(self.rng.integers(self.num_textures)), aff, density, self._tint()))
        self.interest.append(center)

    def finish(self, kind: str, cam_lo, cam_hi, view_distance, shadow_center, shadow_radius, indoor: bool) -> Scene:
        rng, cfg = self.rng, self.config
        f32 = torch.float32
        bc = torch.tensor(np.array([b[0] for b in self.boxes]), dtype=f32).reshape(-1, 3)
        br = torch.tensor(np.array([b[1] for b in self.boxes]), dtype=f32).reshape(-1, 3, 3)
        bh = torch.tensor(np.array([b[2] for b in self.boxes]), dtype=f32).reshape(-1, 3)
        bi = torch.tensor([b[3] for b in self.boxes], dtype=torch.bool)
        bcast = torch.tensor([b[4] for b in self.boxes], dtype=torch.bool)
        sc = torch.tensor(np.array([s[0] for s in self.spheres]), dtype=f32).reshape(-1, 3)
        sr = torch.tensor([s[1] for s in self.spheres], dtype=f32)
        scast = torch.tensor([s[2] for s in self.spheres], dtype=torch.bool)
        faces = self.box_faces + self.sph_faces + ([self.ground_face] if self.ground_face else [])
        # lighting: time of day
        elev = math.radians(rng.uniform(*cfg.sun_elevation_deg))
        azim = rng.uniform(0, 2 * math.pi)
        sun_dir = np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])
        warm = 1.0 - min(1.0, math.degrees(elev) / 45.0)  # low sun -> warm light
        sun_color = np.array([1.0, 0.97 - 0.3 * warm, 0.92 - 0.55 * warm]) * rng.uniform(*cfg.sun_intensity)
        amb = rng.uniform(*cfg.ambient) + (0.12 if indoor else 0.0)
        ambient = amb * np.array([0.85 + 0.15 * warm, 0.9, 1.0 - 0.1 * warm]) * rng.uniform(0.9, 1.1, 3)
        sky_zenith = np.array([0.25, 0.45, 0.85]) * (0.6 + 0.4 * math.sin(elev)) * rng.uniform(0.8, 1.1, 3)
        sky_horizon = np.array([0.85, 0.8 - 0.2 * warm, 0.75 - 0.35 * warm]) * rng.uniform(0.85, 1.05)
        kw = 4
        dirs = rng.normal(size=(kw, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        lengths = rng.uniform(0.7, 6.0, kw)
        waves = np.concatenate([dirs * (2 * math.pi / lengths)[:, None], rng.uniform(0, 2 * math.pi, (kw, 1)),
                                np.full((kw, 1), cfg.modulation / kw)], 1)
        interest = np.array(self.interest) if self.interest else np.zeros((1, 3))
        face_tex = torch.tensor([f[0] for f in faces], dtype=torch.long)
        face_affine = torch.tensor(np.array([f[1] for f in faces]), dtype=f32).reshape(-1, 2, 3)
        face_density = torch.tensor([f[2] for f in faces], dtype=f32)
        face_tint = torch.tensor(np.array([f[3] for f in faces]), dtype=f32).reshape(-1, 3)
        return Scene(
            kind=kind, box_center=bc, box_rot=br, box_half=bh, box_inside=bi, box_caster=bcast,
            sph_center=sc, sph_radius=sr, sph_caster=scast, ground=self.ground_face is not None,
            box_table=torch.cat([br.reshape(-1, 9), bc, bh], 1).contiguous(),
            face_tex=face_tex, face_affine=face_affine, face_density=face_density, face_tint=face_tint,
            face_table=torch.cat([face_affine.reshape(-1, 6), face_density[:, None], face_tint], 1).contiguous(),
            waves=torch.tensor(waves, dtype=f32),
            sun_dir=torch.tensor(sun_dir, dtype=f32), sun_color=torch.tensor(sun_color, dtype=f32),
            ambient=torch.tensor(ambient, dtype=f32),
            sky_horizon=torch.tensor(sky_horizon, dtype=f32), sky_zenith=torch.tensor(sky_zenith, dtype=f32),
            shadow_center=torch.tensor(shadow_center, dtype=f32), shadow_radius=float(shadow_radius),
            cam_lo=torch.tensor(cam_lo, dtype=f32), cam_hi=torch.tensor(cam_hi, dtype=f32),
            interest=torch.tensor(interest, dtype=f32), view_distance=tuple(float(v) for v in view_distance),
        )


def _room(b: _Builder) -> Scene:
    rng = b.rng
    lx, ly, hz = rng.uniform(4, 10), rng.uniform(4, 10), rng.uniform(2.5, 4.0)
    b.box([0, 0, hz / 2], [lx / 2, ly / 2, hz / 2], inside=True, caster=False, interest=False)
    # points on the walls to look at
    for _ in range(4):
        side = int(rng.integers(4))
        u = rng.uniform(-0.4, 0.4)
        pts = {0: [lx / 2, u * ly, 0], 1: [-lx / 2, u * ly, 0], 2: [u * lx, ly / 2, 0], 3: [u * lx, -ly / 2, 0]}
        p = np.array(pts[side], float)
        p[2] = rng.uniform(0.5, hz - 0.5)
        b.interest.append(p)
    for _ in range(int(rng.integers(3, 11))):
        half = np.array([rng.uniform(0.15, 1.0), rng.uniform(0.15, 1.0), rng.uniform(0.15, min(1.1, hz / 2 - 0.1))])
        x = rng.uniform(-lx / 2 + half[0], lx / 2 - half[0])
        y = rng.uniform(-ly / 2 + half[1], ly / 2 - half[1])
        z = half[2] if rng.random() < 0.8 else rng.uniform(half[2], hz - half[2])
        b.box([x, y, z], half, rot=rotation_z(rng.uniform(0, 2 * math.pi)))
    for _ in range(int(rng.integers(0, 4))):
        r = rng.uniform(0.15, 0.6)
        z = r if rng.random() < 0.6 else rng.uniform(r, hz - r)
        b.sphere([rng.uniform(-lx / 2 + r, lx / 2 - r), rng.uniform(-ly / 2 + r, ly / 2 - r), z], r)
    m = 0.35
    return b.finish("room", [-lx / 2 + m, -ly / 2 + m, 0.8], [lx / 2 - m, ly / 2 - m, min(2.0, hz - 0.3)],
                    (0.8, 12.0), [0, 0, hz / 2], math.sqrt(lx * lx + ly * ly) / 2 + 0.5, indoor=True)


def _ground(b: _Builder) -> None:
    b.ground_face = b._face(int(b.rng.integers(b.num_textures)), 6.0)


def _street(b: _Builder) -> Scene:
    rng = b.rng
    _ground(b)
    w = rng.uniform(4, 9)
    walk = rng.uniform(1, 3)
    for sgn in (-1, 1):
        x = -70.0
        while x < 70.0:
            width = rng.uniform(6, 18)
            depth = rng.uniform(8, 16)
            height = rng.uniform(6, 35)
            y = sgn * (w + walk + depth / 2 + rng.uniform(0, 2))
            b.box([x + width / 2, y, height / 2], [width / 2, depth / 2, height / 2],
                  rot=rotation_z(rng.uniform(-0.05, 0.05)))
            b.interest.append(np.array([x + width / 2, sgn * (w + walk), rng.uniform(1, min(height, 10))]))
            x += width + rng.uniform(0, 4)
    for _ in range(int(rng.integers(0, 9))):  # cars
        b.box([rng.uniform(-40, 40), rng.uniform(-w + 1, w - 1), 0.75], [2.1, 0.9, 0.75],
              rot=rotation_z(rng.uniform(-0.15, 0.15) + (math.pi if rng.random() < 0.5 else 0)))
    for _ in range(int(rng.integers(0, 7))):  # poles
        h = rng.uniform(3, 6)
        y = rng.choice([-1, 1]) * (w + rng.uniform(0.3, walk))
        b.box([rng.uniform(-40, 40), y, h / 2], [0.1, 0.1, h / 2], interest=False)
    for _ in range(int(rng.integers(0, 4))):
        r = rng.uniform(0.3, 1.2)
        b.sphere([rng.uniform(-40, 40), rng.uniform(-w + r, w - r), r], r)
    return b.finish("street", [-30, -w + 0.8, 1.2], [30, w - 0.8, 3.0], (4.0, 45.0), [0, 0, 0], 75.0,
                    indoor=False)


def _field(b: _Builder) -> Scene:
    rng = b.rng
    _ground(b)
    radius = rng.uniform(6, 20)
    for _ in range(int(rng.integers(10, 31))):
        a = rng.uniform(0, 2 * math.pi)
        d = radius * math.sqrt(rng.random())
        if rng.random() < 0.65:
            half = rng.uniform(0.15, 1.5, 3)
            z = half[2] if rng.random() < 0.7 else rng.uniform(0.5, 3.0) + half[2]
            b.box([d * math.cos(a), d * math.sin(a), z], half, rot=_random_rotation(rng, 0.6 * (rng.random() < 0.3)))
        else:
            r = rng.uniform(0.2, 1.5)
            z = r if rng.random() < 0.7 else rng.uniform(0.5, 3.0) + r
            b.sphere([d * math.cos(a), d * math.sin(a), z], r)
    if rng.random() < 0.75:
        for _ in range(int(rng.integers(2, 6))):
            a = rng.uniform(0, 2 * math.pi)
            d = radius * 1.3 + rng.uniform(4, 15)
            length, height = rng.uniform(10, 30), rng.uniform(4, 12)
            b.box([d * math.cos(a), d * math.sin(a), height / 2], [0.25, length / 2, height / 2],
                  rot=rotation_z(a), interest=False)
    c = 1.2 * radius
    return b.finish("field", [-c, -c, 0.5], [c, c, 4.0], (2.0, 40.0), [0, 0, 0], 1.3 * radius + 20.0,
                    indoor=False)


def sample_scene(rng: np.random.Generator, config: GeneratorConfig, num_textures: int) -> Scene:
    """Draw one random scene.

    Args:
        rng: numpy random generator (consumed; the scene is a function of its state).
        config: generator options (scene kinds, lighting ranges, texture scales).
        num_textures: tiles in the texture bank the faces index into.

    Returns:
        The :class:`Scene`.
    """
    kind = config.scene_kinds[int(rng.integers(len(config.scene_kinds)))]
    b = _Builder(rng, config, num_textures, config.texture_size)
    return {"room": _room, "street": _street, "field": _field}[kind](b)
