import pytest
import torch

from fmnet.data import SAMPLE_KEYS, check_depth, check_rotation, check_sample, make_sample, sample_from_views


def _views(v=3, h=12, w=16):
    imgs = torch.rand(v, 3, h, w)
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    c2w = torch.eye(4, dtype=torch.float64).repeat(v, 1, 1)
    c2w[:, 0, 3] = torch.arange(v) * 0.1
    return imgs, K, c2w


class TestMakeSample:
    def test_fillers(self):
        imgs, K, _ = _views()
        s = make_sample(imgs[0], imgs[1:], K, None, "x")
        check_sample(s)
        assert tuple(SAMPLE_KEYS) == tuple(s.keys())
        assert not s["has_pose"] and not s["has_depth"] and not s["has_flow"]
        assert torch.equal(s["T_tgt_src"], torch.eye(4).expand(2, 4, 4)) and s["flow"].abs().sum() == 0


class TestSampleFromViews:
    def test_poses_and_flow(self):
        imgs, K, c2w = _views()
        depths = torch.full((3, 1, 12, 16), 2.0)
        s = sample_from_views(imgs, K, c2w, "x", depths)
        check_sample(s)
        # camera i is 0.1 i to the right: X_t = X_s - (0.1 i, 0, 0)
        assert torch.allclose(s["T_tgt_src"][:, 0, 3], torch.tensor([-0.1, -0.2]))
        assert s["has_flow"] and torch.allclose(s["flow"][0, 0][s["flow_valid"][0, 0] > 0], torch.tensor(-1.0))

    def test_bad(self):
        imgs, K, c2w = _views(1)
        with pytest.raises(ValueError, match="at least 2 views"):
            sample_from_views(imgs, K, c2w, "x")


class TestCheckRotation:
    def test_message_says_by_how_much(self):
        check_rotation(torch.eye(3)[None])
        with pytest.raises(ValueError, match=r"max \|R\^T R - I\| = 0.21"):
            check_rotation(torch.eye(3)[None] * 1.1)
        reflect = torch.diag(torch.tensor([1.0, 1.0, -1.0]))
        with pytest.raises(ValueError, match=r"\|det R - 1\| = 2"):
            check_rotation(reflect)


class TestCheckDepth:
    def test_bad(self):
        check_depth(torch.zeros(1, 2, 2))
        with pytest.raises(ValueError, match="non-finite"):
            check_depth(torch.tensor([float("inf")]))
        with pytest.raises(ValueError, match="negative"):
            check_depth(torch.tensor([-1.0]))


class TestCheckSample:
    def test_bad(self):
        imgs, K, _ = _views()
        s = make_sample(imgs[0], imgs[1:], K, None, "x")
        with pytest.raises(ValueError, match="missing keys"):
            check_sample({k: v for k, v in s.items() if k != "flow"})
        s2 = dict(s, targets=s["targets"] * 3)
        with pytest.raises(ValueError, match=r"\[0, 1\]"):
            check_sample(s2)
        s3 = dict(s, depth=torch.zeros(1, 5, 5))
        with pytest.raises(ValueError, match="depth must have shape"):
            check_sample(s3)
