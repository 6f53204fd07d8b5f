"""The generator presets of the generalisation work: `wide` (training) and `heldout` (validation)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fmnet.data import GeneratorConfig
from fmnet.data.config import GENERATOR_PRESETS
from fmnet.data.synthetic import SyntheticDataset
from fmnet.data.textures import PHOTO_NAMES, PROCEDURAL_KINDS, _split
from fmnet.data.trajectory import look_at, target_pose


class TestPresets:
    def test_wide_and_heldout_differ_where_it_matters(self):
        w, h = GeneratorConfig.wide(), GeneratorConfig.heldout()
        assert "field" not in w.scene_kinds and "field" in h.scene_kinds
        assert w.texture_split == "train" and h.texture_split == "val"
        assert h.fov_deg[0] < w.fov_deg[0] and h.fov_deg[1] > w.fov_deg[1]
        assert w.depth_baseline_ratio[0] <= 3 and w.depth_baseline_ratio[1] >= 150
        assert "pan" in w.motions
        assert set(GENERATOR_PRESETS) == {"default", "wide", "heldout"}

    def test_default_is_unchanged(self):
        c = GeneratorConfig()
        assert c.depth_baseline_ratio == (0.0, 0.0) and c.texture_split == "all" and "pan" not in c.motions

    @pytest.mark.parametrize("bad", [dict(depth_baseline_ratio=(0.0, 5.0)), dict(depth_baseline_ratio=(9.0, 3.0)),
                                     dict(texture_split="test")])
    def test_bad_values(self, bad):
        with pytest.raises(ValueError):
            GeneratorConfig(**bad)

    def test_texture_halves_are_disjoint(self):
        for items in (PHOTO_NAMES, PROCEDURAL_KINDS):
            tr, va = _split(list(items), "train"), _split(list(items), "val")
            assert tr and va and not set(tr) & set(va) and sorted(tr + va) == sorted(items)

    def test_dataset_preset_option(self):
        ds = SyntheticDataset(length=2, size=(64, 48), seed=3, preset="wide")
        assert ds.config.texture_split == "train" and ds.config.size == (64, 48)
        with pytest.raises(ValueError, match="preset"):
            SyntheticDataset(length=2, preset="nope")
        with pytest.raises(ValueError, match="either"):
            SyntheticDataset(length=2, preset="wide", config=GeneratorConfig())


def test_pan_motion_is_rotation_heavy():
    rng = np.random.default_rng(0)
    src = look_at(np.array([0.0, 0.0, 1.5]), np.array([5.0, 0.0, 1.5]))
    focus = np.array([5.0, 0.0, 1.5])
    pose = target_pose(rng, src, focus, "pan", baseline=0.05, orbit_deg=15.0, roll_deg=0.0, jitter_deg=0.0)
    R_rel = src[:3, :3].T @ pose[:3, :3]
    ang = math.degrees(math.acos(np.clip((np.trace(R_rel) - 1) / 2, -1, 1)))
    assert np.linalg.norm(pose[:3, 3] - src[:3, 3]) == pytest.approx(0.05)
    assert ang > 10.0


def test_wide_ratio_spread():
    """Depth-to-baseline ratios of generated `wide` samples cover well over a decade."""
    ds = SyntheticDataset(length=12, size=(64, 48), seed=11, preset="wide")
    ratios = []
    for i in range(len(ds)):
        s = ds[i]
        d = s["depth"][s["depth"] > 0]
        ratios.append(float(d.median() / s["T_tgt_src"][0, :3, 3].norm()))
    assert max(ratios) / min(ratios) > 8.0, ratios
