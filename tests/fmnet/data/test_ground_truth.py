import pytest
import torch

from fmnet.data import flow_from_depth


def _setup(b=1, dtype=torch.float64):
    K = torch.tensor([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]], dtype=dtype)[None].expand(b, 3, 3)
    depth = torch.full((b, 1, 24, 32), 4.0, dtype=dtype)
    T = torch.eye(4, dtype=dtype)[None].repeat(b, 1, 1)
    T[:, 0, 3] = 0.4  # X_t = X_s + (0.4, 0, 0): flow = +fx * 0.4 / 4 = +5 px
    return depth, K, T


class TestFlowFromDepth:
    @pytest.mark.parametrize("b", [1, 3])
    def test_plane_translation(self, b):
        depth, K, T = _setup(b)
        flow, valid = flow_from_depth(depth, K, T)
        assert flow.shape == (b, 2, 24, 32) and valid.shape == (b, 1, 24, 32) and valid.dtype == torch.bool
        v = valid.expand_as(flow)
        assert torch.allclose(flow[:, 0][valid[:, 0]], torch.full_like(flow[:, 0][valid[:, 0]], 5.0))
        # the 5 right-most columns leave the image
        assert not valid[..., -5:].any() and valid[..., :-6].all()
        assert (flow[~v] == 0).all()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_occlusion(self, dtype):
        depth, K, T = _setup(1, dtype)
        tgt = depth.clone()
        tgt[..., 10:14, 10:14] = 1.0  # an occluder in front, only in the target
        _, valid_all = flow_from_depth(depth, K, T)
        _, valid = flow_from_depth(depth, K, T, tgt)
        lost = valid_all & ~valid
        # source pixels landing on target columns 10..13 (source columns 5..8) rows 10..13 are occluded
        assert lost[0, 0, 10:14, 5:9].all() and lost.sum() <= 4 * 6, f"{int(lost.sum())} pixels lost"

    def test_unknown_depth(self):
        depth, K, T = _setup()
        depth[..., 0, 0] = 0
        _, valid = flow_from_depth(depth, K, T)
        assert not valid[0, 0, 0, 0]

    def test_bad(self):
        depth, K, T = _setup()
        with pytest.raises(ValueError, match="depth"):
            flow_from_depth(depth[0], K, T)
        bad = depth.clone()
        bad[..., 0, 0] = float("nan")
        with pytest.raises(ValueError, match="non-finite"):
            flow_from_depth(bad, K, T)
        with pytest.raises(ValueError, match="T_tgt_src"):
            flow_from_depth(depth, K, T[:, :3])
        with pytest.raises(ValueError, match="depth_tgt"):
            flow_from_depth(depth, K, T, depth[..., :5])
        with pytest.raises(ValueError, match="rel_tol"):
            flow_from_depth(depth, K, T, rel_tol=0)
        with pytest.raises(ValueError, match="K"):
            flow_from_depth(depth, torch.zeros_like(K), T)
