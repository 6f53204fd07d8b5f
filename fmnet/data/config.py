"""Configuration of the synthetic SfM scene generator.

Every randomised quantity is a ``(low, high)`` range sampled uniformly per scene (or per view); set both ends
equal to fix it. Units are metres and degrees; the world is z-up, cameras follow the OpenCV convention
(x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Dict, Tuple

__all__ = ["GeneratorConfig", "SCENE_KINDS", "MOTION_KINDS", "TEXTURE_SPLITS", "GENERATOR_PRESETS"]

SCENE_KINDS = ("room", "street", "field")
MOTION_KINDS = ("forward", "sideways", "orbit", "roll", "random", "pan")
TEXTURE_SPLITS = ("all", "train", "val")
MAX_SIZE = (8192, 8192)  # largest rendered image side (W, H) ...
MAX_PIXELS = 4096 * 4096  # ... and pixel count: larger sizes are refused before any memory is taken
_CLASSIC_MOTIONS = ("forward", "sideways", "orbit", "roll", "random")

Range = Tuple[float, float]


@dataclass(frozen=True)
class GeneratorConfig:
    """Options of the synthetic scene generator (frozen; derive variants with :meth:`replace`).

    Attributes:
        size: image size ``(W, H)`` in pixels.
        num_views: views per scene, the source included (1 source + ``num_views - 1`` targets).
        scene_kinds: kinds to draw from (``room``, ``street``, ``field``), chosen uniformly per scene.
        fov_deg: horizontal field of view range in degrees (``fx = W / (2 tan(fov / 2))``).
        aspect_jitter: relative range of ``fy / fx - 1`` (0 gives square pixels).
        principal_jitter: principal point offset from the image centre as a fraction of the size.
        motions: camera motion kinds drawn per target (see ``MOTION_KINDS``).
        baseline: target translation as a fraction of the distance to the looked-at point (used when
            ``depth_baseline_ratio`` is ``(0, 0)``).
        depth_baseline_ratio: when not ``(0, 0)``: the ratio of the distance to the looked-at point to the
            translation length, drawn log-uniformly per target from this range (e.g. ``(3, 150)`` spans close-up
            stereo to tiny baselines); replaces ``baseline``.
        orbit_deg: orbit angle around the looked-at point for ``orbit`` motion, and the pan angle of ``pan``
            motion (a rotation-heavy motion: a small translation while the camera turns about the world up axis).
        roll_deg: roll about the optical axis for ``roll`` and ``random`` motion.
        rotation_jitter_deg: extra random rotation of each target after looking at the scene.
        min_overlap: least fraction of source pixels (with depth) that must project into a target; targets are
            re-drawn (with smaller motion) until it holds.
        sun_elevation_deg: sun elevation above the horizon (time of day); low sun gives warm light.
        sun_intensity: sun light scale.
        ambient: ambient light level.
        shadows: cast shadows (shadow map of the scene, the same for all views).
        shadow_map_size: shadow map resolution in texels per side.
        texture_size: side of one texture tile in texels.
        num_textures: tiles in the texture bank (photographs from scikit-image plus procedural textures).
        texture_split: ``"all"`` photographs and procedural kinds, or the disjoint halves ``"train"`` / ``"val"``
            (alternate photographs and procedural kinds), so validation scenes wear textures training never saw.
        texture_seed: seed of the texture bank (fixed so that every worker builds the same bank).
        texture_tile_m: world size of one texture tile in metres (per face; varied per face).
        modulation: amplitude of the world-space colour modulation that breaks tile repetition.
        occlusion_tolerance: relative depth tolerance of the depth test that marks occluded flow invalid.
        max_retries: attempts to draw a valid camera before giving up on a scene.
    """

    size: Tuple[int, int] = (320, 256)
    num_views: int = 2
    scene_kinds: Tuple[str, ...] = SCENE_KINDS
    fov_deg: Range = (50.0, 75.0)
    aspect_jitter: Range = (-0.03, 0.03)
    principal_jitter: Range = (-0.03, 0.03)
    motions: Tuple[str, ...] = _CLASSIC_MOTIONS
    baseline: Range = (0.05, 0.35)
    depth_baseline_ratio: Range = (0.0, 0.0)
    orbit_deg: Range = (5.0, 30.0)
    roll_deg: Range = (-25.0, 25.0)
    rotation_jitter_deg: Range = (0.0, 6.0)
    min_overlap: float = 0.35
    sun_elevation_deg: Range = (12.0, 80.0)
    sun_intensity: Range = (0.6, 1.0)
    ambient: Range = (0.2, 0.45)
    shadows: bool = True
    shadow_map_size: int = 512
    texture_size: int = 256
    num_textures: int = 40
    texture_split: str = "all"
    texture_seed: int = 0
    texture_tile_m: Range = (1.0, 4.0)
    modulation: float = 0.25
    occlusion_tolerance: float = 0.01
    max_retries: int = 20

    def __post_init__(self) -> None:
        w, h = self.size
        if int(w) != w or int(h) != h or w < 8 or h < 8:
            raise ValueError(f"size must be (W, H) with integers >= 8, got {self.size}")
        if w > MAX_SIZE[0] or h > MAX_SIZE[1] or w * h > MAX_PIXELS:
            raise ValueError(f"size {w}x{h} is too large to render: at most {MAX_SIZE[0]} pixels per side and "
                             f"{MAX_PIXELS / 1e6:.1f} megapixels (4096x4096)")
        if self.num_views < 1:
            raise ValueError(f"num_views must be >= 1 (source + targets), got {self.num_views}")
        if not self.scene_kinds or any(k not in SCENE_KINDS for k in self.scene_kinds):
            raise ValueError(f"scene_kinds must be a non-empty subset of {SCENE_KINDS}, got {self.scene_kinds}")
        if not self.motions or any(m not in MOTION_KINDS for m in self.motions):
            raise ValueError(f"motions must be a non-empty subset of {MOTION_KINDS}, got {self.motions}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "Range":
                if len(v) != 2 or v[0] > v[1]:
                    raise ValueError(f"{f.name} must be a (low, high) range with low <= high, got {v}")
        if not (1.0 < self.fov_deg[0] and self.fov_deg[1] < 170.0):
            raise ValueError(f"fov_deg must lie in (1, 170) degrees, got {self.fov_deg}")
        lo, hi = self.depth_baseline_ratio
        if (lo, hi) != (0.0, 0.0) and not 0.0 < lo <= hi:
            raise ValueError(f"depth_baseline_ratio must be (0, 0) (use baseline) or 0 < low <= high, got "
                             f"{self.depth_baseline_ratio}")
        if self.texture_split not in TEXTURE_SPLITS:
            raise ValueError(f"texture_split must be one of {TEXTURE_SPLITS}, got {self.texture_split!r}")
        if not 0.0 <= self.min_overlap < 1.0:
            raise ValueError(f"min_overlap must be in [0, 1), got {self.min_overlap}")
        if self.texture_size < 16 or self.texture_size & (self.texture_size - 1):
            raise ValueError(f"texture_size must be a power of two >= 16, got {self.texture_size}")
        if self.num_textures < 4:
            raise ValueError(f"num_textures must be >= 4, got {self.num_textures}")
        if self.occlusion_tolerance <= 0:
            raise ValueError(f"occlusion_tolerance must be > 0, got {self.occlusion_tolerance}")

    @classmethod
    def wide(cls, **changes: Any) -> "GeneratorConfig":
        """The training distribution that the network cannot memorise (the generalisation issue).

        Depth-to-baseline ratios log-uniform over 3-150, horizontal fields of view 40-100 deg, every motion kind
        (rotation-heavy ``pan`` included), wider lighting, rooms and streets only, the ``train`` half of the
        texture bank. :meth:`heldout` keeps ``field`` scenes and the ``val`` textures for validation.
        """
        base = dict(scene_kinds=("room", "street"), fov_deg=(40.0, 100.0), aspect_jitter=(-0.05, 0.05),
                    principal_jitter=(-0.06, 0.06), motions=MOTION_KINDS, depth_baseline_ratio=(3.0, 150.0),
                    orbit_deg=(3.0, 25.0), rotation_jitter_deg=(0.0, 8.0), sun_intensity=(0.4, 1.2),
                    ambient=(0.1, 0.6), texture_split="train", min_overlap=0.3)
        base.update(changes)
        return cls(**base)

    @classmethod
    def heldout(cls, **changes: Any) -> "GeneratorConfig":
        """A validation configuration that :meth:`wide` never produces as a whole.

        ``field`` scenes (never in :meth:`wide`) beside rooms and streets, all wearing the ``val`` half of the
        texture bank (photographs and procedural kinds training never saw), fields of view 32-110 deg (beyond the
        training range at both ends), depth-to-baseline ratios 2.5-200 and another texture seed.
        """
        base = dict(scene_kinds=SCENE_KINDS, fov_deg=(32.0, 110.0), aspect_jitter=(-0.05, 0.05),
                    principal_jitter=(-0.06, 0.06), motions=MOTION_KINDS, depth_baseline_ratio=(2.5, 200.0),
                    orbit_deg=(3.0, 25.0), rotation_jitter_deg=(0.0, 8.0), sun_intensity=(0.4, 1.2),
                    ambient=(0.1, 0.6), texture_split="val", texture_seed=7, min_overlap=0.3)
        base.update(changes)
        return cls(**base)

    def replace(self, **changes: Any) -> "GeneratorConfig":
        """Return a copy with the given fields changed (the instance itself is never mutated)."""
        return replace(self, **changes)

    def to_dict(self) -> Dict[str, Any]:
        """Plain-dict form (tuples become lists), e.g. for logging or a JSON file."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


GENERATOR_PRESETS = {"default": GeneratorConfig, "wide": GeneratorConfig.wide, "heldout": GeneratorConfig.heldout}
