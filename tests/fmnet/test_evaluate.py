"""fmnet.evaluate: DeMoN-protocol values, the JSON shape, failures, FMDMethod, the tables."""

from __future__ import annotations

import json
import math

import pytest
import torch

import fmgeo
from fmnet.evaluate import (METRICS, FMDMethod, comparison_markdown, evaluate, merge_results, results_csv,
                            results_markdown, sample_metrics)
from tests.fmnet.train.standin import PlaneDataset


def oracle(dataset, rot_offset_deg: float = 0.0, depth_scale: float = 1.0):
    """A method returning the ground truth (rotation turned by ``rot_offset_deg`` about z, depth scaled)."""
    lookup = {}
    for i in range(len(dataset)):
        s = dataset[i]
        lookup[s["source"].sum().item()] = s
    Rz = fmgeo.axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.radians(rot_offset_deg)]))

    def method(source, targets, K):
        s = lookup[source.sum().item()]
        T = s["T_tgt_src"]
        return {"R": T[:, :3, :3] @ Rz, "t": 3.0 * T[:, :3, 3], "depth": s["depth"][0] * depth_scale,
                "failed": False, "info": {"flow": s["flow"]}}

    return method


def failing(source, targets, K):
    return {"R": None, "t": None, "depth": None, "failed": True, "info": {}}


def raising(source, targets, K):
    raise RuntimeError("no features")


class TestSampleMetrics:
    def test_perfect_prediction(self):
        ds = PlaneDataset(num_views=3, length=1)
        m = sample_metrics(oracle(ds, depth_scale=2.5)(ds[0]["source"], None, None), ds[0])
        assert set(m) == set(METRICS)
        assert len(m["rot_deg"]) == 2 and len(m["epe"]) == 2, "one pose/EPE value per target expected"
        for k in METRICS:
            assert max(m[k]) < 1e-3, f"{k} of the ground truth is {m[k]} (scale 2.5 must be removed)"

    def test_known_rotation_error(self):
        ds = PlaneDataset(num_views=2, length=1)
        m = sample_metrics(oracle(ds, rot_offset_deg=7.0)(ds[0]["source"], None, None), ds[0])
        assert abs(m["rot_deg"][0] - 7.0) < 1e-3, f"rotation error {m['rot_deg'][0]} instead of 7 deg"

    def test_missing_ground_truth_is_skipped(self):
        ds = PlaneDataset(num_views=2, length=1, has_flow=False)
        s = dict(ds[0], has_depth=False)
        m = sample_metrics(oracle(PlaneDataset(num_views=2, length=1))(s["source"], None, None), s)
        assert set(m) == {"rot_deg", "trans_deg"}, f"metrics without ground truth reported: {set(m)}"


class TestEvaluate:
    def test_json_shape_and_values(self):
        ds = PlaneDataset(num_views=2, length=3)
        res = evaluate({"oracle": oracle(ds, rot_offset_deg=5.0), "bad": failing, "boom": raising}, ds,
                       progress=False)
        assert list(res) == ["oracle", "bad", "boom"] and list(res["oracle"]) == ["2"]
        e = res["oracle"]["2"]
        assert set(e) == set(METRICS) | {"failures", "samples", "seconds_per_sample"}
        assert all(set(e[k]) == {"median", "mean"} for k in METRICS)
        assert e["samples"] == 3 and e["failures"] == 0 and e["seconds_per_sample"] >= 0
        assert abs(e["rot_deg"]["median"] - 5.0) < 1e-3 and abs(e["rot_deg"]["mean"] - 5.0) < 1e-3
        assert e["l1_rel"]["median"] < 1e-4 and e["epe"]["mean"] < 1e-4
        for name in ("bad", "boom"):
            f = res[name]["2"]
            assert f["failures"] == 3 and f["samples"] == 3 and f["rot_deg"]["median"] is None, f
        json.loads(json.dumps(res))  # JSON-serialisable

    def test_limit_and_views_merge(self):
        a = evaluate({"o": oracle(PlaneDataset(num_views=2, length=4))}, PlaneDataset(num_views=2, length=4),
                     limit=2, progress=False)
        b = evaluate({"o": oracle(PlaneDataset(num_views=4, length=2))}, PlaneDataset(num_views=4, length=2),
                     progress=False)
        merged = merge_results(b, a)
        assert list(merged["o"]) == ["2", "4"], "views must be sorted numerically"
        assert merged["o"]["2"]["samples"] == 2 and merged["o"]["4"]["samples"] == 2

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="methods"):
            evaluate({}, PlaneDataset(length=1))
        with pytest.raises(ValueError, match="limit"):
            evaluate({"f": failing}, PlaneDataset(length=1), limit=0)


class TestTables:
    def test_markdown_and_csv(self):
        ds = PlaneDataset(num_views=2, length=2)
        res = evaluate({"oracle": oracle(ds, rot_offset_deg=2.0), "bad": failing}, ds, progress=False)
        md = results_markdown(res)
        assert md.count("\n") == 4 and "| oracle | 2 |" in md and "2.000 / 2.000" in md, md
        side = comparison_markdown(res)
        assert "| metric | oracle | bad |" in side and "| failures | 0 | 2 |" in side, side
        csv_text = results_csv(res).splitlines()
        assert csv_text[0].startswith("method,views,rot_deg_median") and len(csv_text) == 3, csv_text


class TestFMDMethod:
    def test_shapes(self):
        from fmnet.config import FMDConfig
        from fmnet.model import FMD

        torch.manual_seed(0)
        method = FMDMethod(FMD(FMDConfig.small()).train())
        s = PlaneDataset(num_views=3, size=(70, 50), length=1)[0]
        out = method(s["source"], s["targets"], s["K"])
        assert out["R"].shape == (2, 3, 3) and out["t"].shape == (2, 3) and out["depth"].shape == (50, 70)
        assert out["info"]["flow"].shape == (2, 2, 50, 70) and out["failed"] is False
        assert method.model.training, "FMDMethod must restore the model's training mode"

    def test_bad_input(self):
        from fmnet.config import FMDConfig
        from fmnet.model import FMD

        method = FMDMethod(FMD(FMDConfig.small()))
        with pytest.raises(ValueError, match="targets"):
            method(torch.rand(3, 64, 64), torch.rand(3, 64, 64), torch.eye(3))
        with pytest.raises(ValueError, match="K"):
            method(torch.rand(3, 64, 64), torch.rand(1, 3, 64, 64), torch.eye(4))


class TestGroundTruthPoseMethods:
    def test_gt_pose_is_passed_and_pose_metrics_dropped(self):
        ds = PlaneDataset(num_views=3, length=2)
        inner = oracle(ds)
        seen = []

        class GivenPose:
            uses_gt_pose = True

            def __call__(self, source, targets, K, T_tgt_src=None):
                seen.append(T_tgt_src)
                return dict(inner(source, targets, K), pose_given=True)

        res = evaluate({"given": GivenPose()}, ds, progress=False)
        entry = res["given"]["3"]
        assert len(seen) == 2 and all(T is not None and T.shape == (2, 4, 4) for T in seen)
        for k in ("rot_deg", "trans_deg"):
            assert entry[k]["median"] is None, f"{k} reported for a method given the true pose: {entry[k]}"
        assert entry["l1_rel"]["median"] < 1e-6 and entry["failures"] == 0

    def test_fmd_method_uses_the_given_pose(self):
        from fmnet.config import FMDConfig
        from fmnet.model import FMD

        torch.manual_seed(0)
        ds = PlaneDataset(num_views=2, length=1)
        s = ds[0]
        model = FMD(FMDConfig.small())
        T = s["T_tgt_src"].clone()
        own = FMDMethod(model)(s["source"], s["targets"], s["K"])
        given = FMDMethod(model, gt_pose=True)(s["source"], s["targets"], s["K"], T_tgt_src=T)
        assert given["pose_given"] and not own["pose_given"]
        err = (given["R"] - T[:, :3, :3]).abs().max().item()
        assert err < 1e-5, f"returned rotation differs from the given one by {err}"
        T2 = T.clone()
        T2[:, :3, 3] *= 2.0
        twice = FMDMethod(model, gt_pose=True)(s["source"], s["targets"], s["K"], T_tgt_src=T2)
        ratio = (twice["depth"] / given["depth"].clamp_min(1e-9)).median().item()
        assert abs(ratio - 2.0) < 1e-3, f"metric depth should double with the baseline, ratio {ratio}"
        with pytest.raises(ValueError, match="T_tgt_src"):
            FMDMethod(model, gt_pose=True)(s["source"], s["targets"], s["K"])

    def test_pose_method_replaces_the_network_pose(self):
        from fmnet.config import FMDConfig
        from fmnet.model import FMD

        torch.manual_seed(0)
        ds = PlaneDataset(num_views=2, length=1)
        s = ds[0]
        model = FMD(FMDConfig.small())
        T = s["T_tgt_src"].clone()

        def gt_poses(source, targets, K):
            return {"R": T[:, :3, :3], "t": T[:, :3, 3], "depth": torch.zeros(source.shape[1:]), "failed": False,
                    "info": {"matches": 99}}

        given = FMDMethod(model, gt_pose=True)(s["source"], s["targets"], s["K"], T_tgt_src=T)
        posed = FMDMethod(model, pose_method=gt_poses)(s["source"], s["targets"], s["K"])
        err = (posed["depth"] - given["depth"]).abs().max().item()
        assert err < 1e-5, f"depth with the pose method's (true) poses differs from gt_pose by {err}"
        assert not posed["pose_given"] and posed["info"]["pose_method"] == {"matches": 99}
        res = evaluate({"posed": FMDMethod(model, pose_method=lambda *a: {"failed": True, "info": {}})}, ds,
                       progress=False)
        assert res["posed"]["2"]["failures"] == 1, "a failed pose method must fail the sample"
        with pytest.raises(ValueError, match="not both"):
            FMDMethod(model, gt_pose=True, pose_method=gt_poses)
