import numpy as np
import pytest
import torch

from fmnet.data.scene import points_inside, sample_scene


class TestSampleScene:
    @pytest.mark.parametrize("kind", ["room", "street", "field"])
    def test_kinds(self, small_config, kind):
        s = sample_scene(np.random.default_rng(0), small_config.replace(scene_kinds=(kind,)), 8)
        assert s.kind == kind
        nf = 6 * s.num_boxes + s.num_spheres + int(s.ground)
        assert s.face_tex.shape == (nf,) and s.face_table.shape == (nf, 10)
        assert int(s.face_tex.max()) < 8
        R = s.box_rot
        eye = torch.eye(3).expand_as(R)
        err = (R.transpose(1, 2) @ R - eye).abs().max()
        assert err < 1e-5, f"box rotations not orthonormal by {err:.2e}"
        assert (s.box_half > 0).all() and (s.sph_radius > 0).all()
        assert abs(float(s.sun_dir.norm()) - 1) < 1e-5 and float(s.sun_dir[2]) > 0

    def test_deterministic(self, small_config):
        a = sample_scene(np.random.default_rng(5), small_config, 8)
        b = sample_scene(np.random.default_rng(5), small_config, 8)
        assert a.kind == b.kind and torch.equal(a.box_center, b.box_center) and torch.equal(a.face_tex, b.face_tex)


class TestPointsInside:
    def test_room(self, small_config):
        s = sample_scene(np.random.default_rng(0), small_config.replace(scene_kinds=("room",)), 8)
        far_outside = torch.tensor([[100.0, 0.0, 1.0]])
        assert bool(points_inside(s, far_outside, 0.1)[0]), "a point outside the room shell must be rejected"
        inside_box = s.box_center[1:2]  # a furniture box centre
        assert bool(points_inside(s, inside_box, 0.0)[0])
