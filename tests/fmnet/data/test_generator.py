import pytest
import torch

from fmnet.data import GeneratorConfig, SceneGenerator, check_sample, scene_seed

from .conftest import epipolar_distance, warp_to_source

# Photometric threshold of the GT consistency check: mean |warped target - source| over valid pixels (RGB in
# [0, 1]) must be below 0.03 and below 0.3 x the error of the identity warp. Measured at 320x256 (seeds
# scene_seed(0, 0..7)): 0.002 - 0.018 (identity 0.055 - 0.16). Residuals come from texture filtering differences
# between views (mip level follows the distance) and anti-aliasing-free edges.
MAX_WARP_ERROR = 0.03
MAX_WARP_RATIO = 0.3
MAX_EPIPOLAR_PX = 1e-3


def _check_consistency(s, where):
    valid = s["flow_valid"] > 0
    assert valid.float().mean((1, 2, 3)).min() > 0.15, f"{where}: too little overlap {valid.float().mean((1,2,3))}"
    warped = warp_to_source(s["targets"], s["flow"])
    err = (warped - s["source"][None]).abs().mean(1, keepdim=True)
    ident = (s["targets"] - s["source"][None]).abs().mean(1, keepdim=True)
    e, i = float(err[valid].mean()), float(ident[valid].mean())
    assert e < MAX_WARP_ERROR and e < MAX_WARP_RATIO * i, \
        f"{where}: warp error {e:.4f} (identity {i:.4f}), limits {MAX_WARP_ERROR} and {MAX_WARP_RATIO} x identity"
    dist = epipolar_distance(s)[valid[:, 0]]
    assert float(dist.max()) < MAX_EPIPOLAR_PX, f"{where}: flow off the epipolar line by {float(dist.max()):.2e} px"
    # depth is consistent with the flow: flow is zero exactly where it is invalid
    assert float(s["flow"][~valid.expand_as(s["flow"])].abs().max()) == 0.0


class TestSceneGenerator:
    def test_frames(self, small_generator, small_config):
        fr = small_generator.frames(scene_seed(0, 0))
        w, h = small_config.size
        v = small_config.num_views
        assert fr.images.shape == (v, 3, h, w) and fr.depths.shape == (v, 1, h, w)
        assert fr.cam2world.shape == (v, 4, 4) and fr.K.shape == (3, 3)
        assert fr.images.dtype == torch.float32 and fr.images.min() >= 0 and fr.images.max() <= 1
        assert (fr.depths >= 0).all() and (fr.depths > 0).float().mean() > 0.3
        R = fr.cam2world[:, :3, :3]
        assert (R.transpose(1, 2) @ R - torch.eye(3, dtype=R.dtype)).abs().max() < 1e-9
        assert len(fr.motions) == v - 1

    def test_deterministic(self, small_generator):
        a = small_generator.frames(123)
        b = small_generator.frames(123)
        c = small_generator.frames(124)
        assert torch.equal(a.images, b.images) and torch.equal(a.cam2world, b.cam2world)
        assert not torch.equal(a.images, c.images)

    @pytest.mark.parametrize("index", [0, 1, 2, 3])
    def test_gt_consistency_small(self, small_generator, index):
        s = small_generator.sample(scene_seed(1, index))
        check_sample(s)
        _check_consistency(s, f"small seed index {index}")

    @pytest.mark.parametrize("index", [0, 1])
    def test_gt_consistency_full_size(self, index):
        gen = SceneGenerator(GeneratorConfig(num_views=3))
        s = gen.sample(scene_seed(0, index))
        assert s["source"].shape == (3, 256, 320)
        _check_consistency(s, f"320x256 seed index {index}")

    @pytest.mark.parametrize("kind", ["room", "street", "field"])
    def test_kinds(self, small_config, kind):
        gen = SceneGenerator(small_config.replace(scene_kinds=(kind,), num_views=2))
        fr = gen.frames(7)
        assert fr.kind == kind

    def test_translation_is_large(self, small_generator):
        # median baseline over scenes is a sizeable fraction of the median depth
        ratios = []
        for i in range(4):
            fr = small_generator.frames(scene_seed(2, i))
            base = (fr.cam2world[1:, :3, 3] - fr.cam2world[:1, :3, 3]).norm(dim=1)
            d = fr.depths[0][fr.depths[0] > 0].median()
            ratios.append(float(base.median() / d))
        assert max(ratios) > 0.05, f"baselines are tiny relative to depth: {ratios}"

    def test_bad(self, small_config):
        gen = SceneGenerator(small_config.replace(num_views=1))
        with pytest.raises(ValueError, match="num_views"):
            gen.sample(0)
        with pytest.raises(ValueError, match="index"):
            scene_seed(0, -1)
