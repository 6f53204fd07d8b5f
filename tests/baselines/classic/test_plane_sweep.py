import numpy as np
import pytest
import torch

import fmgeo
from baselines.classic import PlaneSweepConfig, default_depth_range, plane_sweep_cost, plane_sweep_sgm
from baselines.classic._inputs import image_to_gray_tensor
from tests.baselines.conftest import to_tensor


def _poses(room, idx):
    Rs = np.stack([room.T_tgt_src[i][:3, :3] for i in idx])
    ts = np.stack([room.T_tgt_src[i][:3, 3] for i in idx])
    return Rs, ts


def _l1_rel(depth, gt):
    m = fmgeo.depth_metrics(depth[None, None].double(), torch.as_tensor(gt)[None, None].double())
    return float(m["l1_rel"].reshape(-1)[0])


@pytest.fixture(scope="module")
def sweep_two(room):
    Rs, ts = _poses(room, [0, 1])
    return plane_sweep_sgm(room.source, np.stack(room.targets), room.K, Rs, ts, min_depth=2.0, max_depth=12.0)


class TestPlaneSweepSgm:
    def test_quality_bar_two_targets(self, room, sweep_two):
        depth = sweep_two
        assert depth.shape == room.depth.shape and depth.dtype == torch.float32
        err = _l1_rel(depth, room.depth)
        valid = float((depth > 0).float().mean())
        assert err < 0.15, f"L1-rel {err:.4f} with the true poses (bar 0.15)"
        assert valid > 0.7, f"only {valid:.2%} of the pixels valid"
        # metric translation -> metric depth (no rescaling needed)
        m = (depth > 0) & (torch.from_numpy(room.depth) > 0)
        ratio = float((torch.from_numpy(room.depth)[m] / depth[m]).median())
        assert abs(ratio - 1.0) < 0.02, f"median gt/pred {ratio:.4f}: depth does not follow the translation's units"

    def test_quality_bar_one_target_default_range(self, room):
        Rs, ts = _poses(room, [0])
        depth = plane_sweep_sgm(to_tensor(room.source), to_tensor(room.targets[0])[None], torch.tensor(room.K),
                                torch.tensor(Rs), torch.tensor(ts), config=PlaneSweepConfig(num_planes=48))
        err = _l1_rel(depth, room.depth)
        assert err < 0.15, f"L1-rel {err:.4f} with one target and the default range"

    def test_scale_follows_translation(self, room):
        Rs, ts = _poses(room, [0])
        src, tgt = room.source[::2, ::2].copy(), room.targets[0][None, ::2, ::2].copy()
        K = fmgeo.scale_intrinsics(torch.tensor(room.K), 0.5, 0.5)
        cfg = PlaneSweepConfig(num_planes=24)
        d1 = plane_sweep_sgm(src, tgt, K, Rs, ts, min_depth=2.0, max_depth=12.0, config=cfg)
        d2 = plane_sweep_sgm(src, tgt, K, Rs, 2.0 * ts, min_depth=4.0, max_depth=24.0, config=cfg)
        m = (d1 > 0) & (d2 > 0)
        assert m.float().mean() > 0.5 and torch.allclose(d2[m], 2.0 * d1[m], rtol=1e-3), "2 t must give 2 depth"

    def test_invalid_pixels(self, room):
        H, W = 64, 80
        K = fmgeo.scale_intrinsics(torch.tensor(room.K), 0.25, 0.25)
        Rs, ts = _poses(room, [0])
        gray = np.full((H, W, 3), 128, np.uint8)
        flat = plane_sweep_sgm(gray, gray[None], K, Rs, ts)
        assert (flat == 0).all(), f"{int((flat > 0).sum())} pixels valid on a constant image"
        # a target translated so far sideways that it sees nothing of the source: nothing is valid
        src = room.source[::4, ::4].copy()
        unseen = plane_sweep_sgm(src, room.targets[0][None, ::4, ::4].copy(), K, np.eye(3)[None],
                                 np.array([[-50.0, 0.0, 0.0]]), min_depth=2.0, max_depth=12.0)
        assert (unseen == 0).all(), f"{int((unseen > 0).sum())} pixels valid although no target sees them"

    def test_zero_translation(self, room):
        with pytest.raises(ValueError, match="translations are zero"):
            plane_sweep_sgm(room.source, room.targets[0][None], room.K, np.eye(3)[None], np.zeros((1, 3)))

    @pytest.mark.parametrize("near,far", [(0.0, 5.0), (5.0, 2.0), (1.0, float("inf"))])
    def test_bad_range(self, room, near, far):
        Rs, ts = _poses(room, [0])
        with pytest.raises(ValueError, match="min_depth"):
            plane_sweep_sgm(room.source, room.targets[0][None], room.K, Rs, ts, min_depth=near, max_depth=far)

    def test_pose_count_mismatch(self, room):
        Rs, ts = _poses(room, [0, 1])
        with pytest.raises(ValueError, match="one pose per target"):
            plane_sweep_sgm(room.source, room.targets[0][None], room.K, Rs, ts)

    def test_bad_rotation_and_sizes(self, room):
        _, ts = _poses(room, [0])
        with pytest.raises(ValueError, match="rotation"):
            plane_sweep_sgm(room.source, room.targets[0][None], room.K, 2 * np.eye(3)[None], ts)
        Rs, _ = _poses(room, [0])
        with pytest.raises(ValueError, match="sizes differ"):
            plane_sweep_sgm(room.source, room.targets[0][None, :128], room.K, Rs, ts)


class TestPlaneSweepCost:
    def test_true_plane_is_cheapest(self, room):
        Rs, ts = _poses(room, [0])
        gt = torch.from_numpy(room.depth)
        inv = 1.0 / torch.linspace(2.0, 8.0, 25)
        cost, seen = plane_sweep_cost(image_to_gray_tensor(room.source), image_to_gray_tensor(room.targets[0])[None],
                                      torch.tensor(room.K), torch.tensor(Rs), torch.tensor(ts), inv)
        assert cost.shape == (25, *gt.shape) and seen.shape == cost.shape
        assert float(cost.min()) >= 0.0 and float(cost.max()) <= 1.0
        k = (inv[:, None, None] - 1.0 / gt.clamp(min=1e-3)).abs().argmin(0)
        at_truth = cost.gather(0, k[None])[0]
        visible = seen.gather(0, k[None])[0] > 0
        frac = float((at_truth[visible] <= cost.mean(0)[visible]).float().mean())
        assert frac > 0.9, f"the true plane beats the mean cost at only {frac:.2%} of the pixels"


class TestBoxMean:
    @pytest.mark.parametrize("shape, window", [((3, 1, 24, 31), 7), ((1, 1, 5, 9), 7), ((2, 1, 6, 4), 3)])
    def test_matches_the_separable_average(self, shape, window):
        # the shifted adds give the floats of two avg_pool2d without the padding (so the sweep's depth, fmd infer's
        # fused depth, is the same to the last bit), = the mean over the box's pixels inside the image, borders
        # and a box larger than the image included; with autograd too
        import torch.nn.functional as F

        from baselines.classic.plane_sweep import _box

        x = torch.rand(shape, generator=torch.Generator().manual_seed(0))
        r = window // 2
        ref = F.avg_pool2d(x, (1, window), stride=1, padding=(0, r), count_include_pad=False)
        ref = F.avg_pool2d(ref, (window, 1), stride=1, padding=(r, 0), count_include_pad=False)
        H, W = shape[-2:]
        brute = torch.stack([x[..., max(0, i - r):i + r + 1, max(0, j - r):j + r + 1].mean((-1, -2))
                             for i in range(H) for j in range(W)], -1).reshape(shape)
        fast = _box(x, window)
        assert fast.shape == x.shape and fast.dtype == x.dtype
        assert torch.equal(fast, ref)
        torch.testing.assert_close(fast, brute, atol=1e-6, rtol=0)
        g = x.clone().requires_grad_(True)
        _box(g, window).sum().backward()
        g_ref = x.clone().requires_grad_(True)
        F.avg_pool2d(F.avg_pool2d(g_ref, (1, window), stride=1, padding=(0, r), count_include_pad=False),
                     (window, 1), stride=1, padding=(r, 0), count_include_pad=False).sum().backward()
        torch.testing.assert_close(g.grad, g_ref.grad)


class TestDefaultDepthRange:
    def test_parallax(self):
        K = torch.tensor([[300.0, 0, 160], [0, 300.0, 128], [0, 0, 1]], dtype=torch.float64)
        near, far = default_depth_range(K, torch.tensor([[0.5, 0.0, 0.0]]), 256, 320, PlaneSweepConfig())
        assert abs(300.0 * 0.5 / near - 0.25 * 320) < 1e-9 and far > near
