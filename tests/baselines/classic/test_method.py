import numpy as np
import pytest
import torch

import fmgeo
from baselines.classic import ClassicConfig, ClassicMethod, PlaneSweepConfig
from tests.baselines.conftest import textureless, to_tensor


@pytest.fixture(scope="module")
def result(room):
    method = ClassicMethod(ClassicConfig(sweep=PlaneSweepConfig(num_planes=48)))
    return method(to_tensor(room.source), torch.stack([to_tensor(x) for x in room.targets]),
                  torch.tensor(room.K, dtype=torch.float32))


class TestClassicMethod:
    def test_contract(self, room, result):
        H, W = room.depth.shape
        assert set(result) >= {"R", "t", "depth", "failed", "info"}
        assert result["R"].shape == (2, 3, 3) and result["t"].shape == (2, 3) and result["depth"].shape == (H, W)
        for k in ("R", "t", "depth"):
            assert result[k].dtype == torch.float32 and result[k].device.type == "cpu"
        assert result["failed"] is False
        assert len(result["info"]["targets"]) == 2 and result["info"]["depth_targets"] == [0, 1]

    def test_poses(self, room, result):
        T = torch.tensor(np.stack(room.T_tgt_src), dtype=torch.float32)
        r_err = fmgeo.rotation_error_deg(result["R"], T[:, :3, :3])
        t_err = fmgeo.translation_error_deg(result["t"], T[:, :3, 3])
        assert (r_err < 1.0).all() and (t_err < 3.0).all(), f"rotation {r_err.tolist()}, translation {t_err.tolist()}"

    def test_one_scale_for_all_targets(self, room, result):
        t = result["t"]
        gt = np.linalg.norm(room.T_tgt_src[1][:3, 3]) / np.linalg.norm(room.T_tgt_src[0][:3, 3])
        assert abs(float(t[0].norm()) - 1.0) < 1e-5
        ratio = float(t[1].norm())
        assert abs(ratio / gt - 1.0) < 0.05, f"|t1|/|t0| = {ratio:.4f}, truth {gt:.4f}"

    def test_depth(self, room, result):
        m = fmgeo.depth_metrics(result["depth"][None, None].double(), torch.from_numpy(room.depth)[None, None].double())
        assert float(m["l1_rel"].reshape(-1)[0]) < 0.15, f"L1-rel {float(m['l1_rel'].reshape(-1)[0]):.4f}"
        # depth in units of the first (unit) translation
        scale = float(m["scale"].reshape(-1)[0])
        true_scale = float(np.linalg.norm(room.T_tgt_src[0][:3, 3]))
        assert abs(scale / true_scale - 1.0) < 0.05, f"depth scale {scale:.4f} vs |t0| = {true_scale:.4f}"

    def test_failure_is_a_result(self, room):
        flat = to_tensor(textureless(128, 160))
        out = ClassicMethod()(flat, flat[None], torch.tensor(room.K) * torch.tensor([[0.5], [0.5], [1.0]]))
        assert out["failed"] is True and "too few matches" in out["info"]["failure"]
        assert (out["depth"] == 0).all() and torch.equal(out["R"][0], torch.eye(3)) and (out["t"] == 0).all()

    @pytest.mark.parametrize("bad", ["source", "targets", "size", "nan"])
    def test_bad_input(self, room, bad):
        src = to_tensor(room.source)
        tgts = to_tensor(room.targets[0])[None]
        if bad == "source":
            src = src[0]
        elif bad == "targets":
            tgts = tgts[0]
        elif bad == "size":
            tgts = tgts[..., :100]
        else:
            src = src.clone()
            src[0, 0, 0] = float("nan")
        with pytest.raises(ValueError, match="source|targets"):
            ClassicMethod()(src, tgts, torch.tensor(room.K))


class TestClassicMethodOnGeneratedScenes:
    def test_fmnet_synthetic_sample(self):
        """Runs on a sample of the project's scene generator (the evaluation's input); contract only."""
        data = pytest.importorskip("fmnet.data", reason="fmnet.data is not importable")
        s = data.make_dataset("synthetic", None, num_views=2, size=(192, 160), seed=0, length=1)[0]
        out = ClassicMethod(ClassicConfig(sweep=PlaneSweepConfig(num_planes=32)))(s["source"], s["targets"], s["K"])
        n = s["targets"].shape[0]
        assert out["R"].shape == (n, 3, 3) and out["t"].shape == (n, 3) and out["depth"].shape == s["source"].shape[1:]
        assert torch.isfinite(out["depth"]).all() and (out["depth"] >= 0).all()
        if not out["failed"]:
            eye = torch.eye(3).expand(n, 3, 3)
            assert torch.allclose(out["R"].transpose(1, 2) @ out["R"], eye, atol=1e-4)
            assert abs(float(out["t"][0].norm()) - 1.0) < 1e-5
