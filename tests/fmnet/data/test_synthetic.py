import pickle

import pytest

from fmnet.data.config import GeneratorConfig
import torch
from torch.utils.data import DataLoader

from fmnet.data import SAMPLE_KEYS, SyntheticDataset, check_sample, make_dataset

from .conftest import SMALL


class TestSyntheticDataset:
    def test_sample_contract(self):
        ds = SyntheticDataset(5, num_views=3, size=(96, 80), config=SMALL)
        assert len(ds) == 5
        s = ds[0]
        check_sample(s)
        assert set(SAMPLE_KEYS) <= set(s)
        assert s["targets"].shape == (2, 3, 80, 96), "num_views counts the source: 3 views -> 2 targets"
        assert s["has_depth"] and s["has_flow"] and s["has_pose"] and bool(s["view_valid"].all())

    def test_index_is_deterministic(self):
        a = SyntheticDataset(4, size=(96, 80), config=SMALL, seed=3)
        b = SyntheticDataset(4, size=(96, 80), config=SMALL, seed=3)
        assert torch.equal(a[2]["source"], b[2]["source"]) and a[2]["name"] == b[2]["name"]
        assert torch.equal(a[-1]["source"], a[3]["source"])
        c = SyntheticDataset(4, size=(96, 80), config=SMALL, seed=3, offset=2)
        assert torch.equal(c[0]["source"], a[2]["source"]), "offset shifts the scene index"
        assert not torch.equal(a[0]["source"], a[1]["source"])

    def test_pickle_and_dataloader(self):
        ds = SyntheticDataset(2, size=(96, 80), config=SMALL)
        ds[0]
        clone = pickle.loads(pickle.dumps(ds))
        assert clone._generator is None
        batch = next(iter(DataLoader(ds, batch_size=2)))
        assert batch["targets"].shape == (2, 1, 3, 80, 96) and batch["has_flow"].dtype == torch.bool
        assert torch.equal(batch["source"][1], ds[1]["source"])

    def test_make_dataset(self):
        ds = make_dataset("synthetic", num_views=2, size=(96, 80), length=3, config=SMALL)
        assert isinstance(ds, SyntheticDataset) and len(ds) == 3 and ds.config.size == (96, 80)

    def test_generator_overrides(self):
        ds = SyntheticDataset(2, preset="wide", generator={"motions": ["forward", "forward", "pan"], "fov_deg": [60, 70]})
        assert ds.config.motions == ("forward", "forward", "pan") and ds.config.fov_deg == (60, 70)
        assert ds.config.depth_baseline_ratio == GeneratorConfig.wide().depth_baseline_ratio  # the preset stays
        with pytest.raises(ValueError, match="unknown GeneratorConfig fields \\['motion'\\]"):
            SyntheticDataset(2, generator={"motion": ["forward"]})
        with pytest.raises(ValueError, match="size and num_views arguments"):
            SyntheticDataset(2, generator={"size": [64, 64]})
        with pytest.raises(ValueError, match="motions must be"):
            SyntheticDataset(2, generator={"motions": ["flying"]})

    def test_bad(self):
        with pytest.raises(ValueError, match="num_views"):
            SyntheticDataset(3, num_views=1)
        with pytest.raises(ValueError, match="length"):
            SyntheticDataset(0)
        with pytest.raises(IndexError):
            SyntheticDataset(2, config=SMALL, size=(96, 80))[2]
