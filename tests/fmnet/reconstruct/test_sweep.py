"""The keyframes' depth by a plane sweep over their neighbours, on the rendered sequence with its true poses."""

import numpy as np
import pytest

from fmnet.io import read_image
from fmnet.reconstruct import SweepConfig, depth_from_sweep, sweep_keyframes


def _images(paths):
    return [np.clip(read_image(p) * 255.0 + 0.5, 0, 255).astype(np.uint8) for p in paths]


def _warped_prior(depth: np.ndarray) -> np.ndarray:
    """The true depth bent by a left-to-right ramp of -15% .. +15% (a network-like shape error)."""
    u = np.arange(depth.shape[1])[None, :] / depth.shape[1]
    return depth * (0.85 + 0.3 * u)


def test_sweep_recovers_the_depth_a_bent_prior_misses(sequence):
    paths, K, c2w, depths = sequence
    imgs = _images(paths)
    i, nb = 2, [1, 3]
    T = np.stack([np.linalg.inv(c2w[j]) @ c2w[i] for j in nb])
    prior = _warped_prior(depths[i])
    d = depth_from_sweep(imgs[i], [imgs[j] for j in nb], K, T, prior)
    ok = d > 0
    assert d.shape == depths[i].shape and d.dtype == np.float32
    assert ok.mean() > 0.6
    rel = np.abs(d[ok] / depths[i][ok] - 1)
    assert np.median(rel) < 0.02 and np.percentile(rel, 90) < 0.08
    assert np.median(np.abs(prior / depths[i] - 1)) > 0.05  # the prior's shape is not what the sweep returns


def test_sweep_keyframes_runs_the_sequence_and_reports_what_it_cannot_sweep(sequence):
    paths, K, c2w, depths = sequence
    imgs = _images(paths[:4])
    loaded = []

    def image(i):
        loaded.append(i)
        return imgs[i]

    def prior(i):
        return np.zeros_like(depths[i]) if i == 3 else _warped_prior(depths[i])

    out = list(sweep_keyframes(image, prior, K, c2w[:4], SweepConfig(neighbours=1, num_planes=32)))
    assert [i for i, _, _ in out] == [0, 1, 2, 3]
    for i, d, why in out[:3]:
        ok = d > 0
        assert why == "sweep" and np.median(np.abs(d[ok] / depths[i][ok] - 1)) < 0.05
    assert out[3][1] is None and "no valid pixel" in out[3][2]
    assert sorted(set(loaded)) == [0, 1, 2, 3] and len(loaded) == 4  # each image read once with a window of 3


def test_sweep_refuses_bad_input(sequence):
    paths, K, c2w, depths = sequence
    imgs = _images(paths[:2])
    T = np.linalg.inv(c2w[1]) @ c2w[0]
    with pytest.raises(ValueError, match="must be \\(1, 4, 4\\)"):
        depth_from_sweep(imgs[0], [imgs[1]], K, T, depths[0])
    with pytest.raises(ValueError, match="neighbour 0 is"):
        depth_from_sweep(imgs[0], [imgs[1][:-2]], K, T[None], depths[0])
    with pytest.raises(ValueError, match="no neighbouring keyframe"):
        depth_from_sweep(imgs[0], [], K, T[None], depths[0])
    with pytest.raises(ValueError, match="prior_depth must be"):
        depth_from_sweep(imgs[0], [imgs[1]], K, T[None], depths[0][:10])
    with pytest.raises(ValueError, match="N >= 2"):
        next(sweep_keyframes(lambda i: imgs[i], lambda i: depths[i], K, c2w[:1]))
    for bad in ({"neighbours": 0}, {"num_planes": 2}, {"max_side": 8}, {"near_factor": 1.5}, {"window": 4}):
        with pytest.raises(ValueError, match="sweep:"):
            SweepConfig(**bad)
