"""fmnet.evaluate: DeMoN-protocol values, the JSON shape, failures, FMDMethod, the tables."""

from __future__ import annotations

import json
import math

import pytest
import torch

import fmgeo
from fmnet.evaluate import (ENTRY_POINT_GROUP, METRICS, FMDMethod, TrivialMethod, check_method_output,
                            comparison_markdown, evaluate, load_method, merge_results, method_entry_points,
                            overlap_statements, paired_difference, results_csv, results_from_records,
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
        old_keys = set(METRICS) | {"failures", "samples", "seconds_per_sample"}
        new_keys = {"completeness", "intersection", "filled", "penalized", "bootstrap", "failure_reasons"}
        assert set(e) == old_keys | new_keys, "the old fields stay, the new ones sit beside them"
        assert all({"median", "mean"} <= set(e[k]) for k in METRICS)
        assert all(set(e[k]) - {"median", "mean"} == {"median_ci", "mean_ci", "n", "n_samples"} for k in METRICS)
        assert e["samples"] == 3 and e["failures"] == 0 and e["seconds_per_sample"] >= 0
        assert abs(e["rot_deg"]["median"] - 5.0) < 1e-3 and abs(e["rot_deg"]["mean"] - 5.0) < 1e-3
        assert e["l1_rel"]["median"] < 1e-4 and e["epe"]["mean"] < 1e-4
        for name in ("bad", "boom"):
            f = res[name]["2"]
            assert f["failures"] == 3 and f["samples"] == 3 and f["rot_deg"]["median"] is None, f
        assert res["bad"]["2"]["failure_reasons"] == {"reported failure": 3}
        assert res["boom"]["2"]["failure_reasons"] == {"raised RuntimeError": 3}
        assert e["failure_reasons"] == {}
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
        ds = PlaneDataset(num_views=2, length=5)
        res = evaluate({"oracle": oracle(ds, rot_offset_deg=2.0), "bad": failing}, ds, progress=False)
        md = results_markdown(res)
        table = [line for line in md.splitlines() if line.startswith("|")]
        assert len(table) == 4 and "| oracle | 2 |" in md and "2.000 [2.000, 2.000] / 2.000 [2.000, 2.000]" in md, md
        assert "- rot (deg), failures as 180 deg: disjoint: oracle < bad" in md, md
        side = comparison_markdown(res)
        assert "| metric | oracle | bad |" in side and "| failures | 0 | 5 |" in side, side
        csv_text = results_csv(res).splitlines()
        assert csv_text[0].startswith("method,views,rot_deg_median") and len(csv_text) == 3, csv_text
        header = csv_text[0].split(",")
        old_cols = ["method", "views"] + [f"{k}_{s}" for k in METRICS for s in ("median", "mean")] + \
            ["failures", "samples", "seconds_per_sample"]
        assert header[:len(old_cols)] == old_cols, "the old columns keep their order; new ones follow"
        for col in ("l1_rel_median_lo", "completeness_mean", "penalized_rot_deg_median", "intersection_l1_rel_median",
                    "filled_sc_inv_mean_hi", "intersection_samples", "penalty_deg", "bootstrap_seed"):
            assert col in header, col
        rows = [dict(zip(header, line.split(","))) for line in csv_text[1:]]
        assert rows[1]["penalized_rot_deg_median"] == "180" and rows[1]["completeness_median"] == "0"
        assert "completeness" in md and "rot fail=180" in md and "95% interval" in md, md
        few = results_markdown(evaluate({"oracle": oracle(ds, rot_offset_deg=2.0)}, ds, limit=4, progress=False))
        assert "| 2.000 / 2.000 |" in few and "fewer than 5 samples" in few, "4 samples: no intervals"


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


def by_index(dataset):
    """sample index and sample, looked up by the source image (the methods only see the images)."""
    lookup = {}
    for i in range(len(dataset)):
        s = dataset[i]
        lookup[s["source"].sum().item()] = (i, s)
    return lambda source: lookup[source.sum().item()]


def turned(T, deg):
    return T[:, :3, :3] @ fmgeo.axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.radians(deg)]))


class TestFairness:
    def test_refusing_hard_samples_cannot_win_under_the_penalty(self):
        ds = PlaneDataset(num_views=3, length=9)
        find = by_index(ds)

        def honest(source, targets, K):  # answers everything: 1 deg off on easy samples, 30 deg on hard ones
            i, s = find(source)
            T = s["T_tgt_src"]
            return {"R": turned(T, 30.0 if i % 2 == 0 else 1.0), "t": T[:, :3, 3], "depth": s["depth"][0],
                    "failed": False, "info": {}}

        def refuser(source, targets, K):  # the same answers, but it refuses the hard samples
            i, _ = find(source)
            return failing(source, targets, K) if i % 2 == 0 else honest(source, targets, K)

        res = evaluate({"honest": honest, "refuser": refuser}, ds, progress=False)
        h, r = res["honest"]["3"], res["refuser"]["3"]
        assert r["failures"] == 5 and h["failures"] == 0
        assert r["rot_deg"]["median"] < h["rot_deg"]["median"], "without the penalty, refusing looks better"
        for s in ("median", "mean"):
            assert r["penalized"]["rot_deg"][s] >= h["penalized"]["rot_deg"][s], (s, r["penalized"], h["penalized"])
            assert r["penalized"]["trans_deg"][s] >= h["penalized"]["trans_deg"][s], s
        assert r["penalized"]["rot_deg"]["n"] == h["penalized"]["rot_deg"]["n"] == 18, "every pair is scored"
        assert r["penalized"]["rot_deg"]["median"] == 180.0 and abs(h["penalized"]["rot_deg"]["median"] - 30) < 1e-3
        assert h["penalized"]["rot_deg"]["mean"] == pytest.approx(h["rot_deg"]["mean"]), "no failure, no penalty"
        # the refused samples are depth holes too: completeness 4/9 of the samples, constant depth when filled
        assert r["completeness"]["mean"] == pytest.approx(4 / 9) and h["completeness"]["mean"] == 1.0
        assert r["filled"]["l1_rel"]["mean"] > h["filled"]["l1_rel"]["mean"] == pytest.approx(0.0, abs=1e-6)
        # 9 samples, 5 of them hard: the medians' intervals overlap (honest [1, 30], refuser [1, 180]), and say so
        ivs = h["penalized"]["rot_deg"]["median_ci"], r["penalized"]["rot_deg"]["median_ci"]
        assert ivs[0][1] < ivs[1][1] and ivs[0][0] <= ivs[1][1], ivs
        assert "- rot (deg), failures as 180 deg: overlap: honest ~ refuser" in comparison_markdown(res)

    def test_overlap_statements(self):
        def entry(median, lo, hi):
            fig = {"median": median, "mean": median, "median_ci": [lo, hi], "mean_ci": [lo, hi]}
            return {k: dict(fig) for k in METRICS} | {"failures": 0, "samples": 5, "seconds_per_sample": 1.0}

        res = {"a": {"2": entry(1.0, 0.5, 1.5)}, "b": {"2": entry(2.0, 1.4, 3.0)}, "c": {"2": entry(0.1, 0.0, 0.2)}}
        lines = overlap_statements(res, "2")
        assert len(lines) == len(METRICS), lines
        assert lines[0] == "- rot (deg), solved samples: disjoint: c < a, c < b; overlap: a ~ b", lines[0]
        md = comparison_markdown(res)  # entries without the new fields (older JSON) still make a table
        assert "| L1-rel, own valid pixels | 1.000 [0.500, 1.500] / 1.000 [0.500, 1.500] |" in md, md

    def test_common_pixels_filled_holes_and_completeness(self):
        ds = PlaneDataset(num_views=2, length=4)
        find = by_index(ds)

        def left_half(source, targets, K):  # exact depth on the left half, nothing on the right
            _, s = find(source)
            d = s["depth"][0].clone()
            d[:, d.shape[1] // 2:] = 0.0
            return {"R": s["T_tgt_src"][:, :3, :3], "t": s["T_tgt_src"][:, :3, 3], "depth": d, "failed": False,
                    "info": {}}

        def wrong_right(source, targets, K):  # depth everywhere, wrong on the right half
            out = left_half(source, targets, K)
            _, s = find(source)
            d = s["depth"][0].clone()
            d[:, d.shape[1] // 2:] *= 1.0 + 0.5 * (torch.arange(d.shape[1] - d.shape[1] // 2) % 2)
            return dict(out, depth=d)

        res = evaluate({"left": left_half, "all": wrong_right}, ds, progress=False)
        left, full = res["left"]["2"], res["all"]["2"]
        assert left["completeness"]["median"] == 0.5 and full["completeness"]["median"] == 1.0
        assert left["l1_rel"]["median"] < 1e-6 < full["l1_rel"]["median"], "own pixels favour the half map"
        for e in (left, full):
            assert e["intersection"]["samples"] == 4 and e["intersection"]["completeness"]["median"] == 0.5
            assert e["intersection"]["l1_rel"]["median"] < 1e-6, "on the common (left) pixels both are exact"
            assert e["intersection"]["methods"] == ["left", "all"]
        # filled: the half map's right half takes the depth of its last valid column (the plane slopes along x)
        assert 0 < left["filled"]["l1_rel"]["median"] < full["filled"]["l1_rel"]["median"]
        assert full["filled"]["l1_rel"]["median"] == pytest.approx(full["l1_rel"]["median"]), "no hole, no fill"
        # a method that fails everywhere leaves no pixel common to all
        res = evaluate({"left": left_half, "all": wrong_right, "bad": failing}, ds, progress=False)
        for name in ("left", "all", "bad"):
            e = res[name]["2"]
            assert e["intersection"]["samples"] == 0 and e["intersection"]["l1_rel"]["median"] is None, name
            assert e["intersection"]["completeness"]["median"] == 0.0
        assert res["bad"]["2"]["completeness"]["median"] == 0.0

    def test_intervals_contain_the_figures(self):
        ds = PlaneDataset(num_views=3, length=10)
        find = by_index(ds)
        gen = torch.Generator().manual_seed(3)
        offsets = {i: float(torch.rand(1, generator=gen) * 10) for i in range(len(ds))}

        def scattered(source, targets, K):
            i, s = find(source)
            d = s["depth"][0] * (1 + offsets[i] / 20 * torch.rand(s["depth"][0].shape, generator=gen))
            d[: 5 + i] = 0.0
            return {"R": turned(s["T_tgt_src"], offsets[i]), "t": s["T_tgt_src"][:, :3, 3] + 0.01 * offsets[i],
                    "depth": d, "failed": False, "info": {"flow": s["flow"] + offsets[i]}}

        e = evaluate({"m": scattered}, ds, progress=False)["m"]["3"]
        figures = [e[k] for k in METRICS] + [e["completeness"], e["intersection"]["l1_rel"], e["filled"]["sc_inv"],
                                             e["penalized"]["rot_deg"]]
        for f in figures:
            assert f["median_ci"][0] <= f["median"] <= f["median_ci"][1], f
            assert f["mean_ci"][0] <= f["mean"] <= f["mean_ci"][1], f
            assert f["median_ci"][0] < f["median_ci"][1], f"no scatter in {f}"
        assert e["rot_deg"]["n"] == 20 and e["rot_deg"]["n_samples"] == 10
        assert e["bootstrap"] == {"resamples": 1000, "seed": 0, "confidence": 0.95, "unit": "sample",
                                     "min_samples": 5}
        off = evaluate({"m": scattered}, ds, progress=False, resamples=0)["m"]["3"]
        assert off["rot_deg"]["median_ci"] is None and off["rot_deg"]["median"] == e["rot_deg"]["median"]

    def test_old_figures_unchanged(self):
        """The old median / mean are those of the pooled values, whatever the grouping by sample."""
        ds = PlaneDataset(num_views=4, length=5)
        find = by_index(ds)

        def m(source, targets, K):
            i, s = find(source)
            return {"R": turned(s["T_tgt_src"], 1.0 + i), "t": s["T_tgt_src"][:, :3, 3], "depth": s["depth"][0],
                    "failed": False, "info": {}}

        e = evaluate({"m": m}, ds, progress=False)["m"]["4"]
        pooled = torch.tensor([1.0 + i for i in range(5) for _ in range(3)])
        assert e["rot_deg"]["median"] == pytest.approx(float(pooled.median()), abs=1e-4)
        assert e["rot_deg"]["mean"] == pytest.approx(float(pooled.mean()), abs=1e-4)
        assert e["rot_deg"]["n"] == 15 and e["rot_deg"]["n_samples"] == 5


def test_records_give_back_the_results():
    ds = PlaneDataset(num_views=3, length=6)
    records: list = []
    res = evaluate({"oracle": oracle(ds, rot_offset_deg=4.0), "bad": failing}, ds, progress=False, records=records)
    assert len(records) == 12 and {r["method"] for r in records} == {"oracle", "bad"}
    assert all(r["failed"] for r in records if r["method"] == "bad") and records[0]["sample"] == "plane0"
    back = results_from_records(json.loads(json.dumps(records)))
    for name in res:
        a, b = res[name]["3"], back[name]["3"]
        assert a["seconds_per_sample"] == pytest.approx(b["seconds_per_sample"])
        a, b = dict(a, seconds_per_sample=0), dict(b, seconds_per_sample=0)
        assert a == b, name
    other = results_from_records(records, resamples=100, seed=3)
    assert other["oracle"]["3"]["bootstrap"]["seed"] == 3


def test_paired_difference():
    ds = PlaneDataset(num_views=2, length=8)
    find = by_index(ds)

    def off(deg_of):  # rotation error deg_of(i) on sample i
        def method(source, targets, K):
            i, s = find(source)
            return {"R": turned(s["T_tgt_src"], deg_of(i)), "t": s["T_tgt_src"][:, :3, 3], "depth": s["depth"][0],
                    "failed": False, "info": {}}
        return method

    records: list = []
    # the samples differ a lot (1-36 deg), "b" is always 0.5 deg better: overlapping intervals, a clear pairing
    res = evaluate({"a": off(lambda i: 1.0 + 5 * i), "b": off(lambda i: 0.5 + 5 * i)}, ds, progress=False,
                   records=records)
    ia, ib = res["a"]["2"]["rot_deg"]["median_ci"], res["b"]["2"]["rot_deg"]["median_ci"]
    assert ia[0] <= ib[1] and ib[0] <= ia[1], "unpaired intervals overlap"
    d = paired_difference(records, "rot_deg", ("a", "2"), ("b", 2))
    assert d["n"] == 8 and d["lower"] == 8 and d["median"] == pytest.approx(-0.5, abs=1e-3)
    assert d["median_ci"][1] < 0, f"the paired interval must exclude 0: {d}"
    assert paired_difference(records, "epe", ("a", "2"), ("b", "2"))["n"] == 0


# --- methods a user brings (issue 23, section 4) -------------------------------------------------------------


class NeedsArgs:
    def __init__(self, scale):
        self.scale = scale


class BuiltWithoutArgs:
    """A class named as a method is instantiated with no arguments."""

    def __call__(self, source, targets, K):
        return TrivialMethod()(source, targets, K)


def depth_only_oracle(dataset):
    """A depth-only method (``uses_gt_pose``, no R / t) returning twice the true depth, checking the given poses."""
    find = by_index(dataset)

    class DepthOnly:
        uses_gt_pose = True

        def __call__(self, source, targets, K, T_tgt_src):
            _, s = find(source)
            assert torch.equal(T_tgt_src, s["T_tgt_src"]), "the true poses must be passed"
            return {"depth": 2.0 * s["depth"][0], "failed": False, "info": {}}

    return DepthOnly()


class TestMethodOutputs:
    def test_numpy_squeezable_shapes_are_converted(self):
        """numpy outputs, a (1, H, W) depth and a kornia-style t (N, 3, 1) score like the tensors they hold."""
        ds = PlaneDataset(num_views=3, length=3)
        exact = oracle(ds, rot_offset_deg=3.0)

        def as_numpy(source, targets, K):
            out = exact(source, targets, K)
            return {"R": out["R"].numpy(), "t": out["t"][..., None].numpy(), "depth": out["depth"][None].numpy(),
                    "failed": False, "info": {"flow": out["info"]["flow"].numpy()}}

        n, hw = 2, ds[0]["source"].shape[-2:]
        checked = check_method_output(as_numpy(ds[0]["source"], None, None), n, hw)
        assert checked["t"].shape == (2, 3) and checked["depth"].shape == tuple(hw)
        assert isinstance(checked["R"], torch.Tensor) and checked["info"]["flow"].shape == (2, 2, *hw)
        res = evaluate({"torch": exact, "numpy": as_numpy}, ds, progress=False)
        a, b = res["torch"]["3"], res["numpy"]["3"]
        assert b["failures"] == 0 and b["failure_reasons"] == {}, b["failure_reasons"]
        for k in METRICS:
            assert b[k]["median"] == pytest.approx(a[k]["median"], abs=1e-6), k

    @pytest.mark.parametrize("bad, problem", [
        (lambda out: dict(out, R=out["R"][0]), "R shaped (3, 3), expected (N, 3, 3) = (2, 3, 3)"),
        (lambda out: dict(out, t=out["t"][:, None, :]), "t shaped (2, 1, 3), expected (N, 3) = (2, 3)"),
        (lambda out: dict(out, depth=out["depth"][None].expand(2, -1, -1)), "depth shaped (2, 64, 64)"),
        (lambda out: dict(out, depth=out["depth"].tolist()), "depth is a list, expected a torch.Tensor"),
        (lambda out: {k: v for k, v in out.items() if k != "R"}, "R missing"),
        (lambda out: dict(out, depth=out["depth"] * float("nan")), "non-finite depth"),
        (lambda out: (out["R"], out["t"]), "returned tuple, not a dict"),
    ])
    def test_off_protocol_output_fails_with_the_problem_named(self, bad, problem, caplog):
        ds = PlaneDataset(num_views=3, length=3)
        exact = oracle(ds)
        with caplog.at_level("WARNING", logger="fmnet.evaluate"):
            records: list = []
            res = evaluate({"m": lambda s, t, K: bad(exact(s, t, K))}, ds, progress=False, records=records)
        e = res["m"]["3"]
        assert e["failures"] == 3 and len(e["failure_reasons"]) == 1, e["failure_reasons"]
        [(cause, count)] = e["failure_reasons"].items()
        assert count == 3 and cause.startswith("invalid output: ") and problem in cause, cause
        assert problem in records[0]["reason"]
        warnings = [r for r in caplog.records if r.levelname == "WARNING"]
        assert len(warnings) == 1 and problem in warnings[0].getMessage(), "one warning per method and cause"
        with pytest.raises(ValueError, match=problem.split(",")[0].replace("(", r"\(").replace(")", r"\)")):
            check_method_output(bad(exact(ds[0]["source"], None, None)), 2, (64, 64))

    def test_reported_and_raised_causes(self):
        ds = PlaneDataset(num_views=2, length=4)

        class Refusal(RuntimeError):
            reason = "matches"

        def refuses(source, targets, K):
            return {"failed": True, "info": {"reason": "too dark", "failure": "mean intensity 0.01"}}

        def per_target(source, targets, K):  # the classic pipeline's info
            return {"R": None, "failed": True, "info": {"targets": [{"failed": True, "reason": "inliers"}]}}

        def raises(source, targets, K):
            raise Refusal("3 matches")

        records: list = []
        res = evaluate({"refuses": refuses, "per_target": per_target, "raises": raises}, ds, progress=False,
                       records=records)
        assert res["refuses"]["2"]["failure_reasons"] == {"reported failure: too dark": 4}
        assert res["per_target"]["2"]["failure_reasons"] == {"reported failure: inliers": 4}
        assert res["raises"]["2"]["failure_reasons"] == {"raised Refusal (matches)": 4}
        assert records[0]["reason"] == "reported failure: too dark (mean intensity 0.01)"
        assert records[2]["reason"] == "raised Refusal: 3 matches"
        back = results_from_records(json.loads(json.dumps(records)))
        assert {k: v["2"]["failure_reasons"] for k, v in back.items()} == \
            {k: v["2"]["failure_reasons"] for k, v in res.items()}
        csv_rows = results_csv(res).splitlines()
        assert csv_rows[0].endswith(",failure_reasons") and csv_rows[1].endswith(",reported failure: too dark (4)")
        side = comparison_markdown(res)
        assert ("| failure reasons (samples) | reported failure: too dark (4) | reported failure: inliers (4) | "
                "raised Refusal (matches) (4) |") in side, side
        assert "- raises, 2 views: raised Refusal (matches) (4)" in results_markdown(res)

    def test_depth_only_method_is_scored_on_its_depth(self):
        ds = PlaneDataset(num_views=3, length=4)
        res = evaluate({"depth_only": depth_only_oracle(ds), "trivial": TrivialMethod()}, ds, progress=False)
        e = res["depth_only"]["3"]
        assert e["failures"] == 0 and e["failure_reasons"] == {}, e["failure_reasons"]
        assert e["l1_rel"]["median"] < 1e-4 and e["completeness"]["mean"] == 1.0, "scale 2 is removed"
        assert e["rot_deg"]["median"] is None and e["penalized"]["rot_deg"]["median"] is None, "no pose figures"
        assert e["intersection"]["samples"] == 4

    def test_a_bug_of_the_method_stops_with_its_name(self):
        def buggy(source, targets, K):
            return {}["R"]

        with pytest.raises(RuntimeError, match=r"method 'buggy' raised KeyError on sample plane0"):
            evaluate({"buggy": buggy}, PlaneDataset(length=2), progress=False)

    def test_signature_is_checked_before_the_first_sample(self):
        class NoPoseArgument:
            uses_gt_pose = True

            def __call__(self, source, targets, K):
                raise AssertionError("must not be called")

        with pytest.raises(ValueError, match=r"'np' cannot be called as method\(source, targets, K, T_tgt_src"):
            evaluate({"np": NoPoseArgument()}, PlaneDataset(length=1), progress=False)
        with pytest.raises(ValueError, match=r"'two' cannot be called as method\(source, targets, K\)"):
            evaluate({"two": lambda source, targets: {}}, PlaneDataset(length=1), progress=False)


class TestTrivialMethod:
    def test_outputs_follow_the_convention(self):
        s = PlaneDataset(num_views=4, length=1)[0]
        out = TrivialMethod(depth=3.0)(s["source"], s["targets"], s["K"])
        assert torch.equal(out["R"], torch.eye(3).expand(3, 3, 3)) and out["depth"].shape == (64, 64)
        assert torch.equal(out["t"], torch.tensor([[0.0, 0.0, -1.0]] * 3)) and float(out["depth"].min()) == 3.0
        # X_t = R X_s + t: the target camera's centre -R^T t lies one unit in front of the source
        centre = -(out["R"][0].T @ out["t"][0])
        assert torch.equal(centre, torch.tensor([0.0, 0.0, 1.0]))
        with pytest.raises(ValueError, match="depth must be a finite number > 0"):
            TrivialMethod(depth=0.0)

    def test_scores_forward_motion_exactly_and_depth_as_the_best_constant(self):
        ds = PlaneDataset(num_views=2, length=5)
        forward = []
        for i in range(len(ds)):
            s = dict(ds[i])
            T = torch.eye(4)[None].clone()
            T[0, :3, 3] = torch.tensor([0.0, 0.0, -0.3 * (i + 1)])  # the target 0.3 (i + 1) in front of the source
            forward.append(dict(s, T_tgt_src=T, flow=torch.zeros(1, 2, 64, 64)))
        res = evaluate({"trivial": TrivialMethod(), "bad": failing}, forward, progress=False)
        e = res["trivial"]["2"]
        assert e["rot_deg"]["median"] == pytest.approx(0.0, abs=1e-4)
        assert e["trans_deg"]["median"] == pytest.approx(0.0, abs=1e-4), "t = (0, 0, -1) is forward motion"
        for k in ("l1_inv", "sc_inv", "l1_rel"):  # a constant depth: what a failed sample scores when filled
            assert e[k]["mean"] == pytest.approx(res["bad"]["2"]["filled"][k]["mean"], rel=1e-6), k


class TestLoadMethod:
    def test_module_callable(self):
        m = load_method("tests.fmnet.test_evaluate:BuiltWithoutArgs")
        assert isinstance(m, BuiltWithoutArgs), "a class is instantiated with no arguments"
        assert load_method("tests.fmnet.test_evaluate:failing") is failing, "a function is used as it is"
        assert isinstance(load_method("fmnet.evaluate:TrivialMethod"), TrivialMethod)

    @pytest.mark.parametrize("spec, problem", [
        ("no_such_module_xyz:m", "cannot import module 'no_such_module_xyz'.*PYTHONPATH"),
        ("tests.fmnet.test_evaluate:nothing_here", "has no attribute 'nothing_here'"),
        ("tests.fmnet.test_evaluate:NeedsArgs", "instantiated with no arguments, which raised TypeError"),
        ("tests.fmnet.test_evaluate:METRICS", "is a tuple, not callable"),
        ("tests.fmnet.test_evaluate:", "expected 'module:callable'"),
        ("no-such-method", "no entry point of the 'fmd.methods' group"),
    ])
    def test_errors_name_the_problem(self, spec, problem):
        with pytest.raises(ValueError, match=problem):
            load_method(spec)

    def test_entry_points(self, monkeypatch):
        import importlib.metadata as md

        ep = md.EntryPoint(name="mine", value="tests.fmnet.test_evaluate:BuiltWithoutArgs", group=ENTRY_POINT_GROUP)
        other = md.EntryPoint(name="other", value="os:getcwd", group="console_scripts")
        monkeypatch.setattr(md, "entry_points", lambda group=None, **kw: [e for e in (ep, other)
                                                                          if group is None or e.group == group])
        assert set(method_entry_points()) == {"mine"}
        assert isinstance(load_method("mine"), BuiltWithoutArgs)
