"""Training data: the resumable sample stream, batch preparation (views, masks, known poses), augmentation."""

from __future__ import annotations

import itertools

import pytest
import torch
from torch.utils.data import default_collate

import fmgeo
from fmnet.train import (AugmentSection, OptimSection, SizeGroupedBatches, StageConfig, StreamSampler, augment_images,
                         build_dataset, make_loader, perturb_pose, prepare_batch, step_generator)
from tests.fmnet.train.standin import PlaneDataset


def take(it, n):
    return list(itertools.islice(iter(it), n))


class TestStreamSampler:
    def test_epochs_are_permutations(self):
        idx = take(StreamSampler(5, seed=1), 15)
        for e in range(3):
            assert sorted(idx[5 * e:5 * e + 5]) == list(range(5)), f"epoch {e} is not a permutation: {idx}"
        assert idx[:5] != idx[5:10] or idx[5:10] != idx[10:15], "epochs should be shuffled differently"

    @pytest.mark.parametrize("start", [0, 3, 7, 12])
    def test_resume_position(self, start):
        full = take(StreamSampler(5, seed=2), 20)
        assert take(StreamSampler(5, seed=2, start=start), 20 - start) == full[start:], \
            f"stream resumed at {start} differs from the uninterrupted one"

    @pytest.mark.parametrize("start", [0, 4, 5])
    def test_ranks_partition_the_stream(self, start):
        full = take(StreamSampler(7, seed=3), 30)
        r0 = take(StreamSampler(7, seed=3, start=start, rank=0, world=2), 6)
        r1 = take(StreamSampler(7, seed=3, start=start, rank=1, world=2), 6)
        merged = [x for pair in zip(r0, r1) for x in pair] if start % 2 == 0 else \
            [x for pair in zip(r1, r0) for x in pair]
        assert merged == full[start:start + 12], "ranks do not interleave the global stream"

    def test_bad_length(self):
        with pytest.raises(ValueError, match="n must be > 0"):
            StreamSampler(0)


class TestSizeGroupedBatches:
    @staticmethod
    def size_of(i):
        return (64, 32) if i % 3 == 0 else (32, 32)

    def test_every_batch_has_one_size_and_the_stream_order(self):
        batches = take(SizeGroupedBatches(self.size_of, 10, 2, seed=4), 12)
        stream = take(StreamSampler(10, seed=4), 40)
        for b in batches:
            assert len(b) == 2 and len({self.size_of(i) for i in b}) == 1, batches
        # within one size the batches follow the stream's order
        for size in {(64, 32), (32, 32)}:
            got = [i for b in batches for i in b if self.size_of(i) == size]
            want = [i for i in stream if self.size_of(i) == size]
            assert got == want[:len(got)]
        assert {self.size_of(b[0]) for b in batches} == {(64, 32), (32, 32)}

    @pytest.mark.parametrize("start", [0, 1, 5])
    def test_resume_and_ranks(self, start):
        full = take(SizeGroupedBatches(self.size_of, 10, 2, seed=5), 12)
        assert take(SizeGroupedBatches(self.size_of, 10, 2, seed=5, start=start), 12 - start) == full[start:]
        r0 = take(SizeGroupedBatches(self.size_of, 10, 2, seed=5, start=2, rank=0, world=2), 3)
        r1 = take(SizeGroupedBatches(self.size_of, 10, 2, seed=5, start=2, rank=1, world=2), 3)
        assert [b for pair in zip(r0, r1) for b in pair] == full[2:8]

    def test_a_loader_collates_the_batches(self):
        data = [torch.zeros(1, *self.size_of(i)[::-1]) for i in range(9)]
        loader = make_loader(data, 3, SizeGroupedBatches(self.size_of, 9, 3, seed=1), num_workers=0)
        shapes = [tuple(b.shape) for b in itertools.islice(iter(loader), 4)]
        assert set(shapes) == {(3, 1, 32, 64), (3, 1, 32, 32)}, shapes

    def test_bad_batch_size(self):
        with pytest.raises(ValueError, match="batch_size must be > 0"):
            SizeGroupedBatches(self.size_of, 4, 0)


def _batch(num_views=4, b=3):
    ds = PlaneDataset(num_views=num_views, length=b)
    return default_collate([ds[i] for i in range(b)])


class TestPrepareBatch:
    @pytest.mark.parametrize("b", [1, 3])
    def test_pairs(self, b):
        prep = prepare_batch(_batch(2, b), StageConfig(name="flow"), OptimSection(known_pose_prob=0.0),
                             AugmentSection(enabled=False), step_generator(0, 0))
        assert prep["targets"].shape == (b, 1, 3, 64, 64) and prep["view_mask"].shape == (b, 1)
        assert prep["T_in"] is None and prep["pose_known"] is None
        assert torch.equal(prep["source"], _batch(2, b)["source"]), "augmentation off must keep the images"

    def test_views_drawn_in_range_and_masked(self):
        stage = StageConfig(name="fusion", min_views=2, max_views=4, mix_views=True)
        seen = set()
        batch = _batch(4)
        for step in range(12):
            prep = prepare_batch(batch, stage, OptimSection(), AugmentSection(), step_generator(0, step))
            n = prep["targets"].shape[1]
            counts = prep["view_mask"].sum(1)
            seen.update(counts.tolist())
            assert 1 <= n <= 3 and int(counts.max()) == n and int(counts.min()) >= 1, (n, counts)
            missing = ~prep["view_mask"]
            assert float(prep["flow_valid"][missing].abs().sum()) == 0, "masked views must have no valid flow"
        assert seen == {1, 2, 3}, f"numbers of targets drawn: {seen}"

    def test_deterministic_per_step(self):
        stage = StageConfig(name="fusion", max_views=4)
        a = prepare_batch(_batch(4), stage, OptimSection(known_pose_prob=0.5), AugmentSection(), step_generator(1, 5))
        b = prepare_batch(_batch(4), stage, OptimSection(known_pose_prob=0.5), AugmentSection(), step_generator(1, 5))
        assert torch.equal(a["source"], b["source"]) and torch.equal(a["targets"], b["targets"])

    def test_known_poses_are_noisy_ground_truth(self):
        optim = OptimSection(known_pose_prob=1.0, pose_noise_rot_deg=1.0, pose_noise_trans_deg=2.0)
        prep = prepare_batch(_batch(3), StageConfig(name="fusion", min_views=3, max_views=3), optim,
                             AugmentSection(enabled=False), step_generator(0, 1))
        assert bool(prep["pose_known"].all())
        err = fmgeo.rotation_error_deg(prep["T_in"][..., :3, :3], prep["T_gt"][..., :3, :3])
        assert 0 < float(err.max()) < 6, f"rotation noise of std 1 deg gave errors {err}"
        n_in, n_gt = prep["T_in"][..., :3, 3].norm(dim=-1), prep["T_gt"][..., :3, 3].norm(dim=-1)
        assert torch.allclose(n_in, n_gt, atol=1e-5), "the known translation must keep its (metric) length"


class TestPerturbPose:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_noise_level(self, dtype):
        T = torch.eye(4, dtype=dtype).repeat(400, 1, 1)
        T[:, 0, 3] = 1.0
        noisy = perturb_pose(T, 2.0, 4.0, torch.Generator().manual_seed(0))
        assert noisy.dtype == dtype and noisy.shape == T.shape
        rot = fmgeo.rotation_error_deg(noisy[:, :3, :3], T[:, :3, :3]).double()
        tra = fmgeo.translation_error_deg(noisy[:, :3, 3], T[:, :3, 3]).double()
        # |angle| of N(0, sigma): RMS = sigma
        assert abs(rot.pow(2).mean().sqrt().item() - 2.0) < 0.3, f"rotation noise RMS {rot.pow(2).mean().sqrt()}"
        assert tra.mean().item() < 4.0 and tra.max().item() < 20, f"translation noise {tra.mean()}"

    def test_zero_noise_is_identity(self):
        T = fmgeo.pose_from_rt(fmgeo.axis_angle_to_matrix(torch.tensor([[0.1, 0.2, 0.3]])), torch.tensor([[1., 2, 3]]))
        assert torch.allclose(perturb_pose(T, 0.0, 0.0, torch.Generator()), T, atol=1e-6)


class TestAugmentImages:
    def test_range_and_change(self):
        x = torch.rand(4, 3, 16, 16)
        y = augment_images(x, AugmentSection(), torch.Generator().manual_seed(0))
        assert y.shape == x.shape and float(y.min()) >= 0 and float(y.max()) <= 1
        assert float((y - x).abs().mean()) > 1e-3, "augmentation changed nothing"

    def test_disabled(self):
        x = torch.rand(2, 3, 8, 8)
        assert augment_images(x, AugmentSection(enabled=False), torch.Generator()) is x


class TestBuildDataset:
    def test_missing_path(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="data.path"):
            build_dataset("gta", str(tmp_path / "missing"), 2, (64, 64), {})
        with pytest.raises(FileNotFoundError, match="val.path: the 'tum' format needs a dataset path"):
            build_dataset("tum", "", 2, (64, 64), {}, what="val")

    def test_synthetic(self):
        ds = build_dataset("synthetic", "", 2, (64, 64), {"length": 3, "seed": 1})
        again = build_dataset("synthetic", "", 2, (64, 64), {"length": 3, "seed": 1})
        assert len(ds) == 3
        a, b = ds[1], again[1]
        assert a["targets"].shape == (1, 3, 64, 64) and a["has_depth"] and a["has_pose"]
        assert torch.equal(a["source"], b["source"]), "synthetic item 1 differs between two equal datasets"
