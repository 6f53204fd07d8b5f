"""Stage losses: which terms each stage uses, masking of missing ground truth, GT depth normalisation."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import default_collate

from fmnet.train import AugmentSection, OptimSection, StageConfig, normalized_depth, prepare_batch, stage_loss, \
    step_generator, step_metrics
from tests.fmnet.train.standin import PlaneDataset


def fake_output(prep, noise=0.0, with_depth=True):
    """Network-shaped outputs built from the ground truth (plus noise)."""
    import fmgeo

    b, n = prep["targets"].shape[:2]
    H, W = prep["source"].shape[-2:]
    flows = []
    for level in (5, 4, 3, 2, 1):
        f, _ = fmgeo.resample_flow(prep["flow"].reshape(b * n, 2, H, W), prep["flow_valid"].reshape(b * n, 1, H, W),
                                   (H >> level, W >> level))
        flows.append((f + noise).reshape(b, n, 2, H >> level, W >> level).requires_grad_())
    r = fmgeo.matrix_to_axis_angle(prep["T_gt"][..., :3, :3])
    t = prep["T_gt"][..., :3, 3]
    t = t / t.norm(dim=-1, keepdim=True)
    out = {"flows": flows, "rotations": [r + noise] * 3, "translations": [t + noise] * 3}
    if with_depth:
        gt = normalized_depth(prep["depth"], prep["T_gt"], prep["view_mask"], prep["has_pose"])
        out["log_depths"] = [
            torch.nn.functional.interpolate(gt.log(), scale_factor=0.5 ** level, mode="area") + 0.7 + noise
            for level in (3, 2, 1)]
    return out


@pytest.fixture(scope="module")
def prep():
    ds = PlaneDataset(num_views=2, length=2)
    batch = default_collate([ds[0], ds[1]])
    return prepare_batch(batch, StageConfig(name="flow"), OptimSection(known_pose_prob=0.0),
                         AugmentSection(enabled=False), step_generator(0, 0))


class TestStageLoss:
    @pytest.mark.parametrize("stage, keys", [("flow", {"flow", "motion"}), ("depth", {"depth", "gradient"}),
                                             ("fusion", {"depth", "gradient"}),
                                             ("joint", {"flow", "motion", "depth", "gradient"})])
    def test_terms_per_stage(self, prep, stage, keys):
        loss, terms = stage_loss(fake_output(prep, noise=0.3), prep, stage, OptimSection())
        assert set(terms) == keys and loss.ndim == 0 and float(loss.detach()) > 0
        assert float(loss.detach()) == pytest.approx(sum(terms.values()), rel=1e-5)

    def test_ground_truth_output_has_small_loss(self, prep):
        exact = stage_loss(fake_output(prep), prep, "joint", OptimSection())[1]
        noisy = stage_loss(fake_output(prep, noise=0.5), prep, "joint", OptimSection())[1]
        for k in exact:
            assert exact[k] < 0.25 * noisy[k] + 1e-3, f"{k}: ground truth loss {exact[k]} vs noisy {noisy[k]}"

    def test_weights(self, prep):
        base = stage_loss(fake_output(prep, 0.3), prep, "flow", OptimSection())[1]
        w = stage_loss(fake_output(prep, 0.3), prep, "flow", OptimSection(flow_weight=2.0, motion_weight=0.0))[1]
        assert w["flow"] == pytest.approx(2 * base["flow"]) and w["motion"] == 0.0

    def test_no_flow_ground_truth(self, prep):
        p = dict(prep, has_flow=torch.zeros_like(prep["has_flow"]))
        loss, terms = stage_loss(fake_output(prep, 0.3), p, "flow", OptimSection())
        assert terms["flow"] == 0.0 and torch.isfinite(loss), "samples without flow must not count"

    def test_gradient_reaches_outputs(self, prep):
        out = fake_output(prep, 0.3)
        stage_loss(out, prep, "flow", OptimSection())[0].backward()
        assert all(f.grad is not None and torch.isfinite(f.grad).all() for f in out["flows"])


class TestNormalizedDepth:
    def test_units_of_first_valid_translation(self):
        depth = torch.full((2, 1, 4, 4), 6.0)
        T = torch.eye(4).repeat(2, 2, 1, 1)
        T[:, 0, 0, 3], T[:, 1, 0, 3] = 2.0, 3.0
        mask = torch.tensor([[True, True], [False, True]])
        out = normalized_depth(depth, T, mask, torch.tensor([True, True]))
        assert out[0].unique().tolist() == [3.0] and out[1].unique().tolist() == [2.0], out[:, 0, 0, 0]

    def test_zero_translation_keeps_depth(self):
        depth = torch.full((1, 1, 2, 2), 5.0)
        out = normalized_depth(depth, torch.eye(4)[None, None], torch.tensor([[True]]), torch.tensor([True]))
        assert torch.equal(out, depth)


class TestStepMetrics:
    def test_exact_output(self, prep):
        m = step_metrics(fake_output(prep, with_depth=False), prep)
        assert m["rot_deg"] < 1e-2 and m["trans_deg"] < 1e-2, m
        assert m["epe"] < 1.0, f"EPE of the resampled ground truth upsampled back: {m['epe']}"
