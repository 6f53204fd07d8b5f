"""fmnet.stats: bootstrap intervals over samples, depth completeness, nearest-depth hole filling, overlaps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fmnet.stats import bootstrap_interval, depth_completeness, fill_nearest, intervals_overlap


def brute_force(groups, resamples, seed, q=(2.5, 97.5)):
    """The bootstrap written plainly: draw samples, concatenate their values, take the statistics."""
    rng = np.random.default_rng(seed)
    n = len(groups)
    counts = rng.multinomial(n, np.full(n, 1.0 / n), size=resamples)
    med, mean = [], []
    for row in counts:
        vals = np.concatenate([np.asarray(groups[i], float) for i, k in enumerate(row) for _ in range(k)])
        med.append(np.median(vals))
        mean.append(vals.mean())
    return list(np.percentile(med, q)), list(np.percentile(mean, q))


class TestBootstrap:
    def test_matches_the_plain_bootstrap(self):
        rng = np.random.default_rng(4)
        groups = [list(rng.exponential(size=int(rng.integers(1, 5)))) for _ in range(13)]
        iv = bootstrap_interval(groups, resamples=300, seed=7)
        med, mean = brute_force(groups, 300, 7)
        assert np.allclose(iv["median"], med) and np.allclose(iv["mean"], mean), (iv, med, mean)

    @pytest.mark.parametrize("seed", range(6))
    def test_intervals_contain_the_estimates(self, seed):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(5, 60))
        groups = [list(rng.lognormal(size=int(rng.integers(1, 4)))) for _ in range(n)]
        flat = np.concatenate(groups)
        iv = bootstrap_interval(groups, seed=seed)
        assert iv["median"][0] <= np.median(flat) <= iv["median"][1], (iv, np.median(flat))
        assert iv["mean"][0] <= flat.mean() <= iv["mean"][1], (iv, flat.mean())
        assert iv["median"][0] < iv["median"][1], "scattered data must give an interval of some width"

    def test_constant_data_and_too_few_samples(self):
        constant = [[2.0], [2.0, 2.0], [2.0], [2.0], [2.0]]
        assert bootstrap_interval(constant) == {"median": [2.0, 2.0], "mean": [2.0, 2.0]}
        assert bootstrap_interval([[1.0, 5.0, 9.0]], min_samples=1) == {"median": None, "mean": None}, "one sample"
        assert bootstrap_interval([[1.0], [], [float("nan")]], min_samples=2) == {"median": None, "mean": None}
        assert bootstrap_interval([[1.0], [2.0]], resamples=0, min_samples=2) == {"median": None, "mean": None}
        four = [[1.0], [2.0], [3.0], [4.0]]
        assert bootstrap_interval(four) == {"median": None, "mean": None}, "fewer than MIN_SAMPLES = 5 samples"
        assert bootstrap_interval(four + [[5.0]])["median"] is not None
        assert bootstrap_interval(four, min_samples=2)["median"] is not None
        with pytest.raises(ValueError, match="confidence"):
            bootstrap_interval([[1.0], [2.0]], confidence=1.0)
        with pytest.raises(ValueError, match="resamples"):
            bootstrap_interval([[1.0], [2.0]], resamples=-1)

    def test_reproducible_and_seeded(self):
        groups = [[float(x)] for x in np.random.default_rng(0).normal(size=30)]
        assert bootstrap_interval(groups, seed=3) == bootstrap_interval(groups, seed=3)
        assert bootstrap_interval(groups, seed=3) != bootstrap_interval(groups, seed=4)

    def test_width_follows_the_standard_error(self):
        # The median of n normal values has a standard error of about 1.2533 / sqrt(n): a 95% interval about
        # 2 * 1.96 * 1.2533 / sqrt(n) wide; the mean's 2 * 1.96 / sqrt(n).
        rng = np.random.default_rng(1)
        n = 1200
        iv = bootstrap_interval([[float(x)] for x in rng.normal(size=n)])
        w_med, w_mean = np.diff(iv["median"])[0], np.diff(iv["mean"])[0]
        assert w_med == pytest.approx(2 * 1.96 * 1.2533 / math.sqrt(n), rel=0.25), w_med
        assert w_mean == pytest.approx(2 * 1.96 / math.sqrt(n), rel=0.15), w_mean
        few = bootstrap_interval([[float(x)] for x in rng.normal(size=12)])
        assert np.diff(few["mean"])[0] > 2 * w_mean, "12 samples must give a wider interval than 1200"

    def test_samples_are_resampled_whole(self):
        # Two samples: one with nine zeros, one with a single 1. Drawing both copies of the second sample
        # (probability 1/4) gives a mean of 1; resampling the ten values one by one almost never would.
        iv = bootstrap_interval([[0.0] * 9, [1.0]], resamples=2000, min_samples=2)
        assert iv["mean"][1] == pytest.approx(1.0), iv
        assert iv["mean"][0] == pytest.approx(0.0), iv


class TestCompleteness:
    def test_hand_made_mask(self):
        gt = torch.full((4, 4), 3.0)
        gt[0, 0] = 0.0  # no ground truth here ...
        gt[0, 1] = math.nan
        pred = torch.full((4, 4), 2.0)
        pred[0, 0] = 0.0  # ... so this hole does not count
        pred[1, 1] = 0.0
        pred[2, 2] = -1.0
        pred[3, 3] = math.inf
        assert depth_completeness(pred, gt) == pytest.approx(11 / 14)

    def test_edge_cases(self):
        gt = torch.ones(3, 3)
        assert depth_completeness(None, gt) == 0.0
        assert depth_completeness(torch.ones(3, 3), gt) == 1.0
        assert math.isnan(depth_completeness(torch.ones(3, 3), torch.zeros(3, 3)))
        with pytest.raises(ValueError, match="same shape"):
            depth_completeness(torch.ones(2, 3), gt)


class TestFillNearest:
    def test_holes_take_the_nearest_depth(self):
        d = torch.zeros(5, 6)
        d[:, 0] = 1.0
        d[:, 5] = 4.0
        filled = fill_nearest(d)
        assert torch.equal(filled[:, :3], torch.ones(5, 3)) and torch.equal(filled[:, 3:], torch.full((5, 3), 4.0))
        d2 = d.clone()
        d2[2, 2] = math.nan
        d2[2, 1] = 7.0
        f2 = fill_nearest(d2)
        assert f2[2, 2] == 7.0 and f2[2, 1] == 7.0, "a NaN is a hole; valid pixels keep their depth"

    def test_full_and_empty_maps(self):
        d = torch.rand(4, 4) + 0.5
        assert fill_nearest(d) is d
        assert fill_nearest(torch.zeros(4, 4)) is None
        with pytest.raises(ValueError, match="H, W"):
            fill_nearest(torch.ones(1, 4, 4))


def test_intervals_overlap():
    assert intervals_overlap([0, 1], [1, 2]) is True
    assert intervals_overlap([0, 1], [0.2, 0.3]) is True
    assert intervals_overlap([0, 1], [1.5, 2]) is False
    assert intervals_overlap([2, 3], [0, 1]) is False
    assert intervals_overlap(None, [0, 1]) is None


def test_sign_test_p():
    from fmnet.stats import sign_test_p

    assert sign_test_p(0, 5) == pytest.approx(2 / 32)
    assert sign_test_p(5, 5) == pytest.approx(2 / 32)
    assert sign_test_p(29, 44) == pytest.approx(0.0488, abs=5e-4)  # the figure docs/results.md quotes
    assert sign_test_p(22, 44) == 1.0 and sign_test_p(0, 0) == 1.0
    with pytest.raises(ValueError, match="0 <= k <= n"):
        sign_test_p(6, 5)


def test_paired_log_ratio():
    from fmnet.stats import paired_log_ratio, sign_test_p

    rng = np.random.default_rng(1)
    a = np.exp(rng.normal(size=40)) * 10
    half = paired_log_ratio(a, a / 2)
    assert half["n"] == 40 and half["ratio"] == pytest.approx(0.5)
    lo, hi = half["interval"]
    assert lo == pytest.approx(0.5) and hi == pytest.approx(0.5)
    assert half["wilcoxon_p"] < 1e-6
    # B = A times noise centred on 1: the interval covers 1 and the test does not reject
    same = paired_log_ratio(a, a * np.exp(rng.normal(scale=0.3, size=40)))
    assert same["interval"][0] < 1 < same["interval"][1] and same["wilcoxon_p"] > 0.05
    # the size of the differences counts, not only their direction: 20 pairs 10% higher and 20 pairs 3x lower
    mixed = np.concatenate([np.full(20, 1.1), np.full(20, 1 / 3)])
    r = paired_log_ratio(a, a * mixed)
    assert r["ratio"] < 0.7 and r["wilcoxon_p"] < 0.05
    assert sign_test_p(20, 40) == 1.0
    # non-finite pairs are left out; zeros are floored; ties give no test
    r = paired_log_ratio([1.0, float("nan"), 0.0, 2.0], [1.0, 3.0, 0.0, 2.0])
    assert r["n"] == 3 and r["ratio"] == pytest.approx(1.0) and r["interval"] is None and r["wilcoxon_p"] is None
    assert paired_log_ratio(np.ones(6), np.ones(6))["wilcoxon_p"] is None
    assert paired_log_ratio([], [])["ratio"] is None
    with pytest.raises(ValueError, match="pair up"):
        paired_log_ratio([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="floor"):
        paired_log_ratio([1.0], [1.0], floor=0)
