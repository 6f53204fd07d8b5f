import math

import numpy as np
import pytest
import torch

from fmnet.data.raycast import ray_directions, render_views, shadow_map_from_scene
from fmnet.data.scene import sample_scene
from fmnet.data.textures import texture_bank
from fmnet.data.trajectory import intrinsics_from_fov, look_at


def _reference_depth(scene, origin, direction):
    """Brute-force first hit (float64, one ray): slabs for boxes, quadratic for spheres, plane z = 0."""
    best = math.inf
    for k in range(scene.num_boxes):
        R = scene.box_rot[k].double().numpy()
        c = scene.box_center[k].double().numpy()
        e = scene.box_half[k].double().numpy()
        o, d = R.T @ (origin - c), R.T @ direction
        with np.errstate(divide="ignore"):
            t1, t2 = (-e - o) / d, (e - o) / d
        tn, tf = np.minimum(t1, t2).max(), np.maximum(t1, t2).min()
        if bool(scene.box_inside[k]):
            t = tf
        else:
            t = tn if (tn <= tf and tn > 1e-4) else math.inf
        if t > 1e-4:
            best = min(best, t)
    for s in range(scene.num_spheres):
        c = scene.sph_center[s].double().numpy()
        r = float(scene.sph_radius[s])
        oc = origin - c
        a, b, cc = direction @ direction, direction @ oc, oc @ oc - r * r
        disc = b * b - a * cc
        if disc > 0:
            t = (-b - math.sqrt(disc)) / a
            if t > 1e-4:
                best = min(best, t)
    if scene.ground and direction[2] < 0 and origin[2] > 0:
        t = -origin[2] / direction[2]
        if t < 400:
            best = min(best, t)
    return 0.0 if math.isinf(best) else best


class TestRayDirections:
    def test_unit_z(self):
        K = torch.tensor(intrinsics_from_fov(8, 6, 60.0), dtype=torch.float32)
        d = ray_directions(K, torch.eye(4)[None], 6, 8)
        assert d.shape == (1, 6, 8, 3)
        assert torch.allclose(d[..., 2], torch.ones(1, 6, 8))


class TestRenderViews:
    @pytest.mark.parametrize("kind", ["room", "street", "field"])
    def test_depth_matches_reference(self, small_config, kind):
        scene = sample_scene(np.random.default_rng(1), small_config.replace(scene_kinds=(kind,)), 8)
        bank = texture_bank(8, 64, 0)
        eye = (scene.cam_lo + 0.4 * (scene.cam_hi - scene.cam_lo)).double().numpy()
        pose = look_at(eye, scene.interest[0].double().numpy())
        w, h = 48, 40
        K = torch.tensor(intrinsics_from_fov(w, h, 65.0), dtype=torch.float32)
        img, depth = render_views(scene, bank, K, torch.tensor(pose)[None], (w, h),
                                  shadow_map_from_scene(scene, 128))
        assert img.shape == (1, 3, h, w) and depth.shape == (1, 1, h, w)
        assert img.min() >= 0 and img.max() <= 1 and torch.isfinite(depth).all()
        rng = np.random.default_rng(0)
        Kinv = np.linalg.inv(K.double().numpy())
        worst = 0.0
        for _ in range(40):
            u, v = int(rng.integers(w)), int(rng.integers(h))
            dcam = Kinv @ np.array([u, v, 1.0])
            ref = _reference_depth(scene, eye, pose[:3, :3] @ dcam)
            got = float(depth[0, 0, v, u])
            err = abs(got - ref) / max(ref, 1e-6)
            worst = max(worst, err)
            assert err < 1e-3, f"{kind}: depth at ({u},{v}) is {got:.5f}, reference {ref:.5f}"

    def test_depth_only(self, small_config):
        scene = sample_scene(np.random.default_rng(2), small_config, 8)
        K = torch.tensor(intrinsics_from_fov(16, 12, 60.0), dtype=torch.float32)
        pose = torch.tensor(look_at(scene.cam_lo.double().numpy() + 0.5, scene.interest[0].double().numpy()))
        img, depth = render_views(scene, None, K, pose[None], (16, 12), depth_only=True)
        assert img is None and depth.shape == (1, 1, 12, 16)


class TestShadowMap:
    def test_point_under_box_is_shadowed(self, small_config):
        scene = sample_scene(np.random.default_rng(0), small_config.replace(scene_kinds=("field",)), 8)
        smap = shadow_map_from_scene(scene, 256)
        # a point just below a caster, displaced towards the light's opposite direction
        k = int(torch.nonzero(scene.box_caster)[0])
        c = scene.box_center[k]
        probe = (c - scene.sun_dir * (float(scene.box_half[k].norm()) + 0.5))[None]
        lit_probe = (c + scene.sun_dir * (float(scene.box_half[k].norm()) + 0.5))[None]
        assert float(smap.visibility(probe)) < 0.1, "point behind a box (seen from the sun) must be in shadow"
        assert float(smap.visibility(lit_probe)) > 0.9, "point in front of a box (towards the sun) must be lit"
