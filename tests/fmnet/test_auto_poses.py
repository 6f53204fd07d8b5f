"""The default pose of the pipeline (``fmnet.pipeline.auto``): the best source per target, and said which.

A rendered, textured scene from the project's generator (exact poses, depth and flow) at a size where SIFT finds
enough matches; the network is replaced by dicts of known flow and poses, so each source's choice and accuracy is
checked against the truth without a trained network.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import fmgeo
from fmnet.pipeline.auto import (AutoConfig, AutoMethod, TargetPose, auto_poses, joint_pose, network_pose_confidence,
                                 relative_scales)


@pytest.fixture(scope="module")
def scene():
    from fmnet.data import make_dataset

    return make_dataset("synthetic", num_views=3, size=(256, 192), seed=3, length=1)[0]


def _truth_network(scene, n=None, rot_noise_deg=0.0):
    """A stand-in for the network's first pass: the true flow, and the true pose turned by ``rot_noise_deg``."""
    T = scene["T_tgt_src"].double()
    n = n or T.shape[0]
    R = T[:n, :3, :3].clone()
    if rot_noise_deg:
        a = torch.tensor([0.0, np.deg2rad(rot_noise_deg), 0.0], dtype=torch.float64)
        R = fmgeo.axis_angle_to_matrix(a[None]).expand(n, 3, 3) @ R
    return {"flows": _filled_flow(scene)[:n], "R": R, "t": T[:n, :3, 3], "K_net": scene["K"].double()}


def _filled_flow(scene):
    """The true flow, with the rigid flow of the true depth and pose where it is invalid (occluded / outside):
    a dense flow as the network gives one, exact everywhere."""
    T = scene["T_tgt_src"].double()
    n = T.shape[0]
    rigid = fmgeo.rigid_flow(scene["depth"].double()[None].expand(n, 1, *scene["depth"].shape[-2:]),
                             scene["K"].double()[None].expand(n, 3, 3), T[:, :3, :3], T[:, :3, 3])
    rigid = rigid[0] if isinstance(rigid, tuple) else rigid
    return torch.where(scene["flow_valid"].bool(), scene["flow"].double(), rigid).float()


def _errors(records, scene):
    T = scene["T_tgt_src"].double()
    P = torch.stack([r.T for r in records])
    rot = fmgeo.rotation_error_deg(P[:, :3, :3], T[: len(records), :3, :3])
    trans = fmgeo.translation_error_deg(P[:, :3, 3], T[: len(records), :3, 3])
    return rot, trans


class TestAutoPoses:
    def test_classic_first_on_a_textured_scene(self, scene):
        calls = []

        def network():
            calls.append(1)
            return _truth_network(scene)

        recs = auto_poses(scene["source"], scene["targets"], scene["K"], network=network)
        assert [r.source for r in recs] == ["classic", "classic"]
        assert not calls, "the network pass ran although the classic pipeline posed every target"
        rot, trans = _errors(recs, scene)
        assert float(rot.max()) < 0.5 and float(trans.max()) < 5.0, (rot, trans)
        for r in recs:
            assert r.observable and 0.3 < r.confidence <= 1.0 and r.inliers >= 20 and r.matches >= r.inliers
            assert torch.allclose(r.T[:3, 3].norm(), torch.tensor(1.0, dtype=torch.float64))
            d = r.to_dict()
            assert d["pose_source"] == "classic" and "T" not in d and "geometry" not in d

    def test_joint_solve_on_the_flow(self, scene):
        recs = auto_poses(scene["source"], scene["targets"], scene["K"], network=_truth_network(scene),
                          config=AutoConfig(sources=("joint", "network")))
        assert [r.source for r in recs] == ["joint", "joint"]
        rot, trans = _errors(recs, scene)
        assert float(rot.max()) < 0.5 and float(trans.max()) < 5.0, (rot, trans)

    def test_textureless_gets_a_pose_from_the_flow(self, scene):
        flat = torch.full_like(scene["source"], 0.5)  # no SIFT match: the joint solve runs on the flow alone
        recs = auto_poses(flat, torch.full_like(scene["targets"], 0.5), scene["K"], network=_truth_network(scene))
        assert [r.source for r in recs] == ["joint", "joint"] and all("classic" in r.rejected for r in recs)
        rot, trans = _errors(recs, scene)
        assert float(rot.max()) < 0.5 and float(trans.max()) < 5.0, (rot, trans)

    def test_no_geometric_source_falls_back_to_the_network_and_says_why(self, scene):
        flat = torch.full_like(scene["source"], 0.5)
        network = _truth_network(scene, rot_noise_deg=2.0)
        network["flows"] = torch.randn_like(network["flows"]) * 20  # a flow no motion explains
        recs = auto_poses(flat, torch.full_like(scene["targets"], 0.5), scene["K"], network=network)
        for r in recs:
            assert r.source == "network"
            assert "classic" in r.rejected and "joint" in r.rejected, r.rejected
            assert "matches" in r.rejected["classic"] or "few" in r.rejected["classic"]
        # its own flow disagrees with the network's pose: the confidence says so
        assert all(r.confidence < 0.5 for r in recs), [r.confidence for r in recs]

    def test_no_source_left_is_reported_not_guessed(self, scene):
        flat = torch.full_like(scene["source"], 0.5)
        [r] = auto_poses(flat, torch.full_like(scene["targets"][:1], 0.5), scene["K"], network=None)
        assert r.source == "none" and not r.observable and r.confidence == 0.0
        assert torch.equal(r.T, torch.eye(4, dtype=torch.float64))

    def test_bad_sources_refused(self):
        with pytest.raises(ValueError, match="sources"):
            AutoConfig(sources=("classic", "magic"))
        with pytest.raises(ValueError, match="sources"):
            AutoConfig(sources=())


def test_network_confidence_true_vs_wrong_pose(scene):
    T = scene["T_tgt_src"].double()
    flow = _filled_flow(scene)[0]
    good, n = network_pose_confidence(flow, scene["K"], T[0, :3, :3], T[0, :3, 3])
    wrong, _ = network_pose_confidence(flow, scene["K"], T[0, :3, :3], torch.tensor([1.0, 0.0, 0.0]).double())
    assert n > 100 and good / n > 0.95 and wrong / n < good / n - 0.3, (good, wrong, n)


def test_joint_pose_refuses_too_few_points(scene):
    from baselines.classic import ClassicFailure

    with pytest.raises(ClassicFailure) as exc:
        joint_pose(np.zeros((5, 2)), np.zeros((5, 2)), scene["K"], 4.0, 50, 0.3)
    assert exc.value.reason == "matches"


def test_relative_scales_classic_and_flow(scene):
    T = scene["T_tgt_src"].double()
    true = float(T[1, :3, 3].norm() / T[0, :3, 3].norm())
    recs = auto_poses(scene["source"], scene["targets"], scene["K"], network=None)
    P = torch.stack([r.T for r in recs])
    from_classic = relative_scales(P, scene["flow"], scene["K"], recs)
    unit = torch.stack([r.T for r in recs])
    from_flow = relative_scales(unit, scene["flow"].double(), scene["K"], None)
    assert from_classic[0] == 1 and from_flow[0] == 1
    assert abs(float(from_classic[1]) / true - 1) < 0.05, (float(from_classic[1]), true)
    assert abs(float(from_flow[1]) / true - 1) < 0.05, (float(from_flow[1]), true)


def test_target_pose_record_is_json_friendly():
    import json

    r = TargetPose(torch.eye(4, dtype=torch.float64), "network", 3, 4, 0.75, rejected={"classic": "too few"})
    assert json.loads(json.dumps(r.to_dict()))["pose_source"] == "network"


def test_auto_method_contract(scene):
    import fmnet

    torch.manual_seed(0)
    model = fmnet.FMD(fmnet.FMDConfig.small()).eval()
    out = AutoMethod(model)(scene["source"], scene["targets"], scene["K"])
    n = scene["targets"].shape[0]
    assert out["R"].shape == (n, 3, 3) and out["t"].shape == (n, 3) and out["depth"].shape == (192, 256)
    assert out["failed"] is False and out["info"]["pose_sources"] == ["classic", "classic"]
    assert torch.isfinite(out["depth"]).all() and torch.isfinite(out["t"]).all()
    rot = fmgeo.rotation_error_deg(out["R"].double(), scene["T_tgt_src"][:, :3, :3].double())
    assert float(rot.max()) < 0.5
    T = scene["T_tgt_src"].double()  # the second translation on the first one's scale
    true = float(T[1, :3, 3].norm() / T[0, :3, 3].norm())
    assert abs(float(out["t"][1].norm() / out["t"][0].norm()) / true - 1) < 0.1
    with pytest.raises(ValueError, match="targets"):
        AutoMethod(model)(scene["source"], scene["targets"][:, :, :10], scene["K"])


def test_sweep_fused_depth_takes_the_sweep_where_confident(scene):
    from fmnet.pipeline.auto import sweep_fused_depth

    T = scene["T_tgt_src"].double()
    gt = scene["depth"].double()
    flat = torch.full_like(scene["depth"], float(gt[gt > 0].median()))  # a "network" that knows nothing
    recs = auto_poses(scene["source"], scene["targets"], scene["K"], network=None)
    fused = sweep_fused_depth(flat, scene["source"], scene["targets"], scene["K"], T, recs)
    assert fused.shape == flat.shape and torch.isfinite(fused).all() and (fused > 0).all()
    filled = fused.flatten().mode().values  # the network's (constant) depth, put on the sweep's scale
    moved = (fused - filled).abs() > 1e-6  # the sweep's pixels
    assert 0.2 < float(moved.float().mean()) < 1.0
    rel = ((fused.double() - gt).abs() / gt)[moved & (gt > 0)]
    flat_rel = ((flat.double() - gt).abs() / gt)[moved & (gt > 0)]
    assert float(rel.median()) < 0.05 and float(rel.median()) < 0.5 * float(flat_rel.median())


def test_sweep_validity_adds_the_sweeps_pixels_only_along_an_observable_pose():
    from fmnet.pipeline.auto import sweep_validity

    valid = torch.zeros(1, 4, 4, dtype=torch.bool)
    valid[0, 0] = True
    sweep = torch.zeros(1, 4, 4, dtype=torch.bool)
    sweep[0, 3] = True
    info = {"per_target": [{"translation_observable": True, "identical_to_source": False}]}
    out = sweep_validity(valid, sweep, info)
    assert out[0, 0].all() and out[0, 3].all() and not out[0, 1:3].any()
    unobservable = {"per_target": [{"translation_observable": False, "identical_to_source": False}]}
    assert torch.equal(sweep_validity(valid, sweep, unobservable), valid)
    copy = {"per_target": [{"translation_observable": None, "identical_to_source": True}]}
    assert torch.equal(sweep_validity(valid, sweep, copy), valid)


def test_the_classic_runs_verdict_is_the_observability_check_on_the_same_images(scene):
    """``TargetPose.observability`` (what ``source_validity`` reuses) equals ``translation_observability`` run
    again: on a textured pair, a pure rotation of the source and a blank view."""
    import cv2

    from baselines.classic import PoseConfig, translation_observability

    K = scene["K"].double()
    src = scene["source"]
    H_rot = (K @ fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, 0.06, 0.02]], dtype=torch.float64))[0]
             @ torch.linalg.inv(K)).numpy()
    img = (src.permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    rotated = cv2.warpPerspective(img, H_rot, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REFLECT)
    targets = torch.stack([scene["targets"][0], torch.from_numpy(rotated).permute(2, 0, 1).float() / 255,
                           torch.full_like(src, 0.5)])
    recs = auto_poses(src, targets, scene["K"], network=None, config=AutoConfig(sources=("classic", "network")))
    again = [translation_observability(src, t, K, PoseConfig()) for t in targets]
    assert [r.observability["observable"] for r in recs] == [a["observable"] for a in again] == [True, False, None]
    for r, a in zip(recs, again):
        for key in ("rotation_inlier_ratio", "num_matches"):
            assert r.observability[key] == pytest.approx(a[key]) if a[key] is not None else r.observability[key] is None
    assert "observability" not in recs[0].to_dict()


def test_source_validity_matches_only_the_targets_without_a_verdict(scene, monkeypatch):
    import fmnet.pipeline.validity as validity

    calls = []
    real = validity._observability

    def spy(src, tgts, K):
        calls.append(len(tgts))
        return real(src, tgts, K)

    monkeypatch.setattr(validity, "_observability", spy)
    flows = _filled_flow(scene)
    T = scene["T_tgt_src"].double()
    args = (flows, scene["K"].double(), T, ["a", "b"], "src", scene["source"], scene["targets"])
    given = [{"observable": False, "rotation_inlier_ratio": 0.95, "num_matches": 50, "num_inliers": 50}, None]
    _, info, warnings = validity.source_validity(*args, observability=given)
    assert calls == [1], "only the target without a verdict is matched"
    assert [p["translation_observable"] for p in info["per_target"]] == [False, True]
    assert any(w.startswith("src -> a: translation unobservable") for w in warnings)
    with pytest.raises(ValueError, match="one entry per target"):
        validity.source_validity(*args, observability=[None])
