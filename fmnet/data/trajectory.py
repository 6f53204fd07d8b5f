"""Camera placement for the generator: look-at poses and target motions relative to a source camera.

Poses are camera-to-world ``(4, 4)`` with OpenCV camera axes (x right, y down, z forward) in a z-up world.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

__all__ = ["look_at", "intrinsics_from_fov", "target_pose", "small_rotation"]

_UP = np.array([0.0, 0.0, 1.0])


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0, up: Optional[np.ndarray] = None) -> np.ndarray:
    """Camera-to-world pose at ``eye`` looking at ``target``.

    Args:
        eye: (3,) camera centre.
        target: (3,) point on the optical axis.
        roll: rotation about the optical axis in radians (positive turns the image clockwise).
        up: (3,) world up (default z); a fallback axis is used when looking straight up or down.

    Returns:
        (4, 4) float64 camera-to-world pose.
    """
    up = _UP if up is None else np.asarray(up, float)
    f = np.asarray(target, float) - np.asarray(eye, float)
    n = np.linalg.norm(f)
    if n < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    f = f / n
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:
        r = np.cross(f, np.array([1.0, 0.0, 0.0]))
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    c, s = math.cos(roll), math.sin(roll)
    r, d = c * r + s * d, -s * r + c * d
    pose = np.eye(4)
    pose[:3, :3] = np.stack([r, d, f], 1)
    pose[:3, 3] = eye
    return pose


def intrinsics_from_fov(width: int, height: int, fov_deg: float, aspect: float = 1.0,
                        principal: tuple = (0.0, 0.0)) -> np.ndarray:
    """Pinhole K for a horizontal field of view (pixel centres at integer coordinates).

    Args:
        width, height: image size.
        fov_deg: horizontal field of view in degrees.
        aspect: ``fy / fx``.
        principal: principal point offset from the image centre as fractions of (W, H).

    Returns:
        (3, 3) float64 K.
    """
    fx = width / (2 * math.tan(math.radians(fov_deg) / 2))
    return np.array([[fx, 0.0, (width - 1) / 2 + principal[0] * width],
                     [0.0, fx * aspect, (height - 1) / 2 + principal[1] * height],
                     [0.0, 0.0, 1.0]])


def small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """Rotation about a random axis by an angle uniform in [0, max_deg] degrees, (3, 3)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = math.radians(rng.uniform(0, max_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(ang) * k + (1 - math.cos(ang)) * k @ k


def target_pose(rng: np.random.Generator, source: np.ndarray, focus: np.ndarray, motion: str, baseline: float,
                orbit_deg: float, roll_deg: float, jitter_deg: float) -> np.ndarray:
    """A target camera relative to a source camera that looks at ``focus``.

    Args:
        rng: random generator.
        source: (4, 4) source camera-to-world.
        focus: (3,) point the source looks at (targets keep it in view).
        motion: ``forward`` (along the optical axis), ``sideways`` (in the image plane), ``orbit`` (around the
            focus point about the world up axis), ``roll`` (translation plus roll about the optical axis) or
            ``random`` (any direction, any roll) or ``pan`` (a small translation in any direction while the
            camera turns by ``orbit_deg`` about the world up axis: rotation-heavy).
        baseline: translation length in metres (for ``orbit``: the angle is ``orbit_deg`` instead).
        orbit_deg: orbit angle in degrees (signed randomly).
        roll_deg: roll angle in degrees for ``roll`` and ``random``.
        jitter_deg: extra random rotation in degrees applied after looking at the focus.

    Returns:
        (4, 4) float64 camera-to-world pose of the target.
    """
    eye = source[:3, 3]
    right, down, fwd = source[:3, 0], source[:3, 1], source[:3, 2]
    roll = math.radians(rng.uniform(-2.0, 2.0))
    look = focus
    if motion == "forward":
        step = fwd * baseline * rng.choice([1.0, -1.0], p=[0.75, 0.25])
        new = eye + step + (right * rng.normal() + down * rng.normal()) * 0.15 * baseline
    elif motion == "sideways":
        ang = rng.uniform(-0.5, 0.5) + (math.pi if rng.random() < 0.5 else 0.0)
        new = eye + baseline * (math.cos(ang) * right + math.sin(ang) * down)
        if rng.random() < 0.4:  # parallel (non-converging) stereo
            look = focus + (new - eye)
    elif motion == "orbit":
        ang = math.radians(orbit_deg) * rng.choice([-1.0, 1.0])
        rel = eye - focus
        c, s = math.cos(ang), math.sin(ang)
        rel = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
        new = focus + rel + _UP * rng.normal() * 0.1 * np.linalg.norm(rel) * math.sin(abs(ang))
    elif motion == "roll":
        d = rng.normal(size=3)
        new = eye + baseline * d / np.linalg.norm(d)
        roll = math.radians(roll_deg)
    elif motion == "pan":  # rotation-heavy: a small translation while turning about the world up axis
        d = rng.normal(size=3)
        new = eye + baseline * d / np.linalg.norm(d)
        ang = math.radians(orbit_deg) * rng.choice([-1.0, 1.0])
        rel = focus - eye
        c, s = math.cos(ang), math.sin(ang)
        look = new + np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
    elif motion == "random":
        d = rng.normal(size=3)
        new = eye + baseline * d / np.linalg.norm(d)
        look = focus + rng.normal(size=3) * 0.08 * np.linalg.norm(focus - eye)
        roll = math.radians(roll_deg)
    else:
        raise ValueError(f"motion must be one of forward, sideways, orbit, roll, random, pan; got {motion!r}")
    if np.linalg.norm(look - new) < 0.2 * np.linalg.norm(focus - eye):  # walked onto the focus point
        look = new + fwd * np.linalg.norm(focus - eye)
    pose = look_at(new, look, roll=roll)
    pose[:3, :3] = pose[:3, :3] @ small_rotation(rng, jitter_deg)
    return pose
