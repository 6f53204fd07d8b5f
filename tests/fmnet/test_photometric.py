"""Answers that say when they cannot be trusted: overlap of unrelated images, an unobservable translation in
FMD.predict, and both in the pipeline's validity."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import fmgeo
import fmnet
from fmnet.data import make_dataset
from fmnet.model import DEFAULT_WEIGHTS
from fmnet.photometric import (MATCH_NCC, MAX_ROTATION_RATIO, MIN_OVERLAP, flow_overlap, patch_ncc,
                               rotation_photometric_ratio, support_from_flow, warp_by_flow)
from fmnet.pipeline.validity import source_validity

SIZE = (160, 128)


@pytest.fixture(scope="module")
def scenes():
    """Two generated scenes (different seeds): a source, a translating target with its true flow, and K."""
    a = make_dataset("synthetic", num_views=2, size=SIZE, seed=0, length=1)[0]
    b = make_dataset("synthetic", num_views=2, size=SIZE, seed=7, length=1)[0]
    return a, b


@pytest.fixture(scope="module")
def scene320():
    """A generated scene at 320x240 (the shipped network's flow is poor at 160x128): its target 1 translates."""
    return make_dataset("synthetic", num_views=3, size=(320, 240), seed=0, length=1)[0]


def _turn(src: torch.Tensor, K: torch.Tensor, deg: float, axis=(0.0, 1.0, 0.15)) -> tuple[torch.Tensor, torch.Tensor]:
    """The source seen after a pure rotation, and the rotation."""
    a = torch.tensor(axis, dtype=torch.float64)
    R = fmgeo.axis_angle_to_matrix(a / a.norm() * np.radians(deg))
    img = np.ascontiguousarray(src.permute(1, 2, 0).numpy())
    Hm = (K.double() @ R @ torch.linalg.inv(K.double())).numpy()
    size = (src.shape[-1], src.shape[-2])
    turned = cv2.warpPerspective(img, Hm, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return torch.from_numpy(turned).permute(2, 0, 1).float(), R


class TestOverlap:
    def test_same_scene_with_its_flow_overlaps(self, scenes):
        s = scenes[0]
        _, overlap = flow_overlap(s["source"][None], s["targets"][:1], s["flow"][:1])
        assert float(overlap[0]) > 2 * MIN_OVERLAP, float(overlap[0])

    def test_unrelated_noise_and_blank_do_not(self, scenes):
        a, b = scenes
        g = torch.Generator().manual_seed(0)
        noise = torch.rand(2, 3, SIZE[1], SIZE[0], generator=g)
        grey = torch.full((1, 3, SIZE[1], SIZE[0]), 0.5)
        flow = a["flow"][:1]  # any smooth flow, as a network returns one
        for name, src, tgt in (("other scene", a["source"][None], b["targets"][:1]),
                               ("noise", noise[:1], noise[1:]), ("grey", grey, grey)):
            _, overlap = flow_overlap(src, tgt, flow)
            assert float(overlap[0]) < MIN_OVERLAP / 2, (name, float(overlap[0]))

    def test_real_kitchen_against_office(self, real_data):
        def read(p):
            img = cv2.resize(cv2.imread(str(p))[:, :, ::-1], SIZE, interpolation=cv2.INTER_AREA)
            return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float()[None] / 255

        kitchen = sorted((real_data / "7scenes_redkitchen").glob("*.color.jpg"))
        office = real_data / "tum_fr1_xyz_pairs" / "case_1" / "img_prev.png"
        if len(kitchen) < 3 or not office.is_file():
            pytest.skip("7-Scenes / TUM frames missing")
        K = torch.tensor([[[146.25, 0.0, 79.75], [0.0, 146.25, 63.75], [0.0, 0.0, 1.0]]])
        model = fmnet.load()
        src = read(kitchen[0])
        same = model.predict(src, read(kitchen[2])[:, None], K)
        other = model.predict(src, read(office)[:, None], K)
        assert float(same.overlap[0, 0]) >= MIN_OVERLAP, float(same.overlap[0, 0])
        assert float(other.overlap[0, 0]) < MIN_OVERLAP, float(other.overlap[0, 0])
        assert not bool(other.valid.any()), "a kitchen and an office gave valid depth"


class TestRotationRatio:
    def test_pure_rotation_with_a_noisy_flow_is_explained_by_the_rotation(self, scenes):
        s = scenes[0]
        K = s["K"][None]
        tgt, R = _turn(s["source"], s["K"], 6.0)
        torch.manual_seed(0)
        depth = torch.full((1, 1, SIZE[1], SIZE[0]), 4.0, dtype=torch.float64)
        flow = fmgeo.rigid_flow(depth, K.double(), R[None], torch.zeros(1, 3, dtype=torch.float64)).float()
        noisy = flow + 1.5 * torch.randn_like(flow)  # about a network's flow error
        ratio, R_fit = rotation_photometric_ratio(s["source"][None], tgt[None], noisy, K)
        assert float(ratio[0]) <= MAX_ROTATION_RATIO * 0.8, float(ratio[0])
        assert float(fmgeo.rotation_error_deg(R_fit.double(), R[None])) < 0.3

    def test_translation_is_not(self, scenes):
        s = scenes[0]
        ratio, _ = rotation_photometric_ratio(s["source"][None], s["targets"][:1], s["flow"][:1], s["K"][None])
        assert float(ratio[0]) > MAX_ROTATION_RATIO * 1.2, float(ratio[0])

    def test_bad_shapes_are_refused(self, scenes):
        s = scenes[0]
        with pytest.raises(ValueError, match="flow must be"):
            rotation_photometric_ratio(s["source"][None], s["targets"][:1], s["flow"][0], s["K"][None])
        with pytest.raises(ValueError, match="K must be"):
            rotation_photometric_ratio(s["source"][None], s["targets"][:1], s["flow"][:1], s["K"])


def _reference_overlap(source: torch.Tensor, target: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """The overlap as first written: two patch_ncc calls, the source's texture from patch_ncc(s, s)."""
    s = source.mean(1, keepdim=True)
    warped, inside = warp_by_flow(target.mean(1, keepdim=True), flow)
    ncc, textured = patch_ncc(s, warped)
    matched = inside & textured & (ncc >= MATCH_NCC)
    _, tex = patch_ncc(s, s)
    n = tex.flatten(1).float().sum(1)
    frac = (matched.flatten(1).float().sum(1) / n.clamp_min(1.0)).clamp(max=1.0)
    return torch.where(n >= 0.01 * tex[0].numel(), frac, torch.zeros_like(frac))


class TestSupportFromFlow:
    """The one-pass check FMD.predict uses gives what the two separate checks give, pair by pair, and the overlap
    what its first two-pass form gave."""

    def test_same_values_as_the_two_checks(self, scenes):
        a, b = scenes
        tgt, _ = _turn(a["source"], a["K"], 6.0)
        torch.manual_seed(1)
        noisy = a["flow"][:1] + 1.5 * torch.randn_like(a["flow"][:1])
        # the same scene with its flow, a pure rotation with a noisy flow, unrelated images, a flow off the image
        src = torch.stack([a["source"], a["source"], a["source"], b["source"]])
        tg = torch.cat([a["targets"][:1], tgt[None], b["targets"][:1], b["targets"][:1]])
        fl = torch.cat([a["flow"][:1], noisy, a["flow"][:1], torch.full_like(a["flow"][:1], 500.0)])
        K = torch.stack([a["K"], a["K"], a["K"], b["K"]])
        matched, overlap, ratio, R = support_from_flow(src, tg, fl, K)
        m2, o2 = flow_overlap(src, tg, fl)
        r2, R2 = rotation_photometric_ratio(src, tg, fl, K)
        assert torch.equal(matched, m2) and torch.equal(overlap, o2)
        assert torch.equal(ratio, r2) and torch.allclose(R, R2, atol=1e-12, rtol=0)
        assert torch.equal(overlap, _reference_overlap(src, tg, fl))
        assert overlap[0] > MIN_OVERLAP > overlap[2] and ratio[1] < MAX_ROTATION_RATIO < ratio[0]
        assert ratio[3] == 1.0 and overlap[3] == 0.0  # nothing lands in the target: undecided, no overlap

    def test_bad_shapes_are_refused(self, scenes):
        s = scenes[0]
        with pytest.raises(ValueError, match="K must be"):
            support_from_flow(s["source"][None], s["targets"][:1], s["flow"][:1], s["K"])
        with pytest.raises(ValueError, match="must share B, H and W"):
            support_from_flow(s["source"][None], s["targets"][:1, :, :-2], s["flow"][:1], s["K"][None])


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="shipped weights not built")
class TestPredictSaysWhen:
    @pytest.fixture(scope="class")
    def model(self):
        return fmnet.load()

    def test_pure_rotation_has_no_valid_pixel(self, model, scene320):
        s = scene320
        tgt, _ = _turn(s["source"], s["K"], 8.0)
        res = model.predict(s["source"][None], tgt[None, None], s["K"][None])
        assert res.translation_observable.tolist() == [[False]], (res.translation_observable, res.degeneracy)
        assert not bool(res.valid.any()), f"{float(res.valid.float().mean()):.0%} of a pure rotation valid"
        turn_ratio = float(res.rotation_ratio[0, 0])
        moved = model.predict(s["source"][None], s["targets"][None, 1:], s["K"][None])
        assert res.rotation_ratio.shape == (1, 1) and res.rotation_ratio.dtype == torch.float32
        assert turn_ratio > 0.5 > float(moved.rotation_ratio[0, 0]), (turn_ratio, moved.rotation_ratio)

    def test_rotation_sigma_is_given_for_estimated_poses_only(self, model, scene320):
        s = scene320
        T = s["T_tgt_src"][None].float()
        res = model.predict(s["source"][None], s["targets"][None], s["K"][None], T_tgt_src=T,
                            pose_known=torch.tensor([[True, False]]))
        sig = res.rotation_sigma_deg
        assert sig.shape == (1, 2) and sig.dtype == torch.float32
        assert float(sig[0, 0]) == 0.0 and 0.0 < float(sig[0, 1]) < 180.0
        small = model.predict(s["source"][None], s["targets"][None, 1:], s["K"][None], working_size=(160, 128))
        assert small.rotation_sigma_deg.shape == (1, 1) and 0.0 < float(small.rotation_sigma_deg[0, 0]) < 180.0
        # a failed pose (non-finite) gets 180, not an error
        R = res.R.clone()
        R[0, 1] = float("nan")
        failed = fmnet.model.rotation_sigma_deg(res.flows, s["K"][None], R, res.t)
        assert failed[0, 1].item() == 180.0 and 0.0 < failed[0, 0].item() < 180.0

    def test_translating_pair_stays_valid(self, model, scene320):
        s = scene320
        res = model.predict(s["source"][None], s["targets"][None, 1:], s["K"][None])
        assert res.translation_observable.tolist() == [[True]] and float(res.overlap[0, 0]) >= MIN_OVERLAP
        assert float(res.valid.float().mean()) > 0.5

    def test_noise_and_grey_have_no_valid_pixel(self, model):
        g = torch.Generator().manual_seed(1)
        K = torch.tensor([[[140.0, 0.0, 79.5], [0.0, 140.0, 63.5], [0.0, 0.0, 1.0]]])
        noise = torch.rand(1, 2, 3, SIZE[1], SIZE[0], generator=g)
        grey = torch.full((1, 2, 3, SIZE[1], SIZE[0]), 0.5)
        for name, imgs in (("noise", noise), ("grey", grey)):
            res = model.predict(imgs[:, 0], imgs[:, 1:], K)
            assert float(res.overlap[0, 0]) < MIN_OVERLAP and not bool(res.valid.any()), name

    def test_known_pose_is_trusted(self, model, scenes):
        s = scenes[0]
        tgt, R = _turn(s["source"], s["K"], 8.0)
        T = torch.eye(4)[None, None].clone()
        T[0, 0, :3, :3] = R.float()
        T[0, 0, 0, 3] = 0.5
        res = model.predict(s["source"][None], tgt[None, None], s["K"][None], T_tgt_src=T)
        assert res.translation_observable.tolist() == [[True]]


class TestPipelineValidity:
    def test_unrelated_target_is_left_out_with_a_warning(self, scenes):
        a, b = scenes
        K = a["K"].double()
        T = a["T_tgt_src"].double()
        flows = torch.cat([a["flow"][:1], a["flow"][:1]])
        targets = torch.cat([a["targets"][:1], b["targets"][:1]])
        valid, info, warnings = source_validity(flows, K, T.expand(2, 4, 4), ["same", "other"], "src",
                                                a["source"], targets)
        same, other = info["per_target"]
        assert same["overlapping"] and same["overlap"] >= MIN_OVERLAP and same["valid_fraction"] > 0.5
        assert not other["overlapping"] and other["valid_fraction"] == 0.0
        assert info["overlapping_targets"] == 1 and info["min_overlap"] == MIN_OVERLAP
        assert any("other: the images do not overlap" in w for w in warnings), warnings
        alone, info1, _ = source_validity(flows[1:], K, T, ["other"], "src", a["source"], targets[1:])
        assert not bool(alone.any()) and info1["usable_parallax"] is False


    def test_a_wrong_flow_between_matching_views_blames_the_flow(self, scenes):
        """Where SIFT matches agree on one motion, the views overlap: a failed overlap check is the flow's fault."""
        a, b = scenes
        flows = b["flow"][:1]  # another scene's flow: it does not follow this pair's motion
        T = a["T_tgt_src"][:1].double()
        seen = {"observable": True, "rotation_inlier_ratio": 0.2, "num_matches": 400, "num_inliers": 250}
        few = {"observable": True, "rotation_inlier_ratio": 0.2, "num_matches": 12, "num_inliers": 9}
        for verdict, expected in ((seen, "the network's flow does not follow the motion"),
                                  (few, "the images do not overlap")):
            valid, info, warnings = source_validity(flows, a["K"].double(), T, ["t"], "src", a["source"],
                                                    a["targets"][:1], observability=[verdict])
            assert not info["per_target"][0]["overlapping"] and not bool(valid.any())
            assert any(expected in w for w in warnings), warnings
        assert any("250 features match" in w for w in source_validity(
            flows, a["K"].double(), T, ["t"], "src", a["source"], a["targets"][:1], observability=[seen])[2])


@pytest.mark.parametrize("shape,radius", [((2, 3, 40, 52), 3), ((1, 1, 5, 4), 3), ((1, 2, 9, 9), 1)])
def test_box_mean_is_the_mean_of_the_pixels_inside_the_image(shape, radius):
    from fmnet.photometric import _box_mean

    x = torch.rand(shape, generator=torch.Generator().manual_seed(sum(shape)))
    ref = torch.nn.functional.avg_pool2d(x.double(), 2 * radius + 1, 1, radius, count_include_pad=False)
    torch.testing.assert_close(_box_mean(x, radius), ref.float(), atol=1e-6, rtol=0)
