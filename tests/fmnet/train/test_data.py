"""Training data: the resumable sample stream, batch preparation (views, masks, known poses), augmentation."""

from __future__ import annotations

import itertools

import pytest
import torch
from torch.utils.data import default_collate

import fmgeo
from fmgeo.losses import warp_by_flow
from fmnet.train import (AugmentSection, OptimSection, SizeGroupedBatches, StageConfig, StreamSampler, augment_images,
                         build_dataset, derotate_targets, make_loader, perturb_pose, prepare_batch, step_generator)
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


def _smooth_targets(batch):
    """The targets replaced by smooth images, so that two bilinear warps of them agree to a few 1e-3."""
    b, n, _, H, W = batch["targets"].shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    img = torch.stack([0.5 + 0.4 * torch.sin(xs / 7.0), 0.5 + 0.4 * torch.cos(ys / 9.0),
                       0.5 + 0.2 * torch.sin((xs + ys) / 11.0)])
    out = dict(batch)
    out["targets"] = img.expand(b, n, 3, H, W).clone()
    return out


class TestDerotateTargets:
    def _derotated(self, noise_deg=0.0, seed=0):
        batch = _smooth_targets(_batch(3, 2))
        T = batch["T_tgt_src"].to(torch.float64)
        g = torch.Generator().manual_seed(seed)
        b, n = T.shape[:2]
        noise = fmgeo.axis_angle_to_matrix(torch.randn(b, n, 3, generator=g, dtype=torch.float64)
                                           * torch.pi / 180 * noise_deg)
        R_by = T[..., :3, :3] @ noise
        which = torch.ones(b, n, dtype=torch.bool)
        return batch, derotate_targets(batch["targets"], batch["K"], T, batch["flow"].to(torch.float64),
                                       batch["flow_valid"], which, R_by), R_by

    def test_by_the_true_rotation_the_pair_is_a_translation(self):
        batch, (_, T, _, _, _), _ = self._derotated()
        err = fmgeo.rotation_error_deg(T[..., :3, :3], torch.eye(3, dtype=T.dtype).expand_as(T[..., :3, :3]))
        assert float(err.max()) < 1e-9, err
        assert torch.allclose(T[..., :3, 3].norm(dim=-1), batch["T_tgt_src"][..., :3, 3].norm(dim=-1).double(),
                              atol=1e-6), "the baseline length must be kept"

    @pytest.mark.parametrize("noise_deg", [0.0, 3.0])
    def test_flow_is_the_rigid_flow_of_the_new_pose(self, noise_deg):
        batch, (_, T, flow, valid, _), _ = self._derotated(noise_deg)
        b, n, _, H, W = flow.shape
        depth = batch["depth"].to(torch.float64)[:, None].expand(b, n, 1, H, W).reshape(b * n, 1, H, W)
        K = batch["K"].to(torch.float64)[:, None].expand(b, n, 3, 3).reshape(b * n, 3, 3)
        Tf = T.reshape(b * n, 4, 4)
        rigid = fmgeo.rigid_flow(depth, K, Tf[:, :3, :3], Tf[:, :3, 3]).reshape(b, n, 2, H, W)
        m = valid.expand_as(flow) > 0
        assert float(m.float().mean()) > 0.5, "most of the flow should stay valid after a few degrees"
        assert float((flow - rigid)[m].abs().max()) < 1e-3  # px; the given flow is float32

    def test_warped_target_shows_the_same_scene_point(self):
        batch, (tg, _, flow, valid, content), _ = self._derotated(2.0)
        b, n, _, H, W = flow.shape
        old = warp_by_flow(batch["targets"].reshape(b * n, 3, H, W).double(),
                           batch["flow"].reshape(b * n, 2, H, W).double())[0]
        new = warp_by_flow(tg.reshape(b * n, 3, H, W).double(), flow.reshape(b * n, 2, H, W))[0]
        seen = warp_by_flow(content.reshape(b * n, 1, H, W).double(), flow.reshape(b * n, 2, H, W))[0] > 0.999
        m = (valid.reshape(b * n, 1, H, W) > 0) & seen & (batch["flow_valid"].reshape(b * n, 1, H, W) > 0)
        m = m.expand_as(old)
        assert float(m.float().mean()) > 0.3
        assert float((old - new)[m].abs().median()) < 2e-3 and float((old - new)[m].abs().max()) < 0.05

    def test_content_marks_the_repeated_border(self):
        _, (_, _, _, _, content), _ = self._derotated(10.0, seed=3)
        assert 0.3 < float(content.mean()) < 1.0, "a 10-degree turn must leave some border outside the view"

    def test_nothing_chosen_changes_nothing(self):
        batch = _batch(2, 2)
        which = torch.zeros(2, 1, dtype=torch.bool)
        R = torch.eye(3).expand(2, 1, 3, 3)
        tg, T, flow, valid, content = derotate_targets(batch["targets"], batch["K"], batch["T_tgt_src"],
                                                       batch["flow"], batch["flow_valid"], which, R)
        assert tg is batch["targets"] and T is batch["T_tgt_src"] and bool((content == 1).all())

    def test_prepare_batch(self):
        batch = _batch(2, 3)
        stage, aug = StageConfig(name="flow"), AugmentSection(enabled=False)
        off = prepare_batch(batch, stage, OptimSection(known_pose_prob=0.5), aug, step_generator(0, 4))
        ref = prepare_batch(batch, stage, OptimSection(known_pose_prob=0.5, derotate_prob=0.0, derotate_noise_deg=7.0),
                            aug, step_generator(0, 4))
        assert "target_content" not in off and torch.equal(off["T_in"], ref["T_in"]), \
            "derotate_prob = 0 must draw nothing (the streams of runs without it are kept)"
        on = prepare_batch(batch, stage, OptimSection(known_pose_prob=0.0, derotate_prob=1.0, derotate_noise_deg=0.0),
                           aug, step_generator(0, 4))
        R = on["T_gt"][..., :3, :3]
        err = fmgeo.rotation_error_deg(R.double(), torch.eye(3, dtype=torch.float64).expand(R.shape))
        assert float(err.max()) < 1e-4 and on["target_content"].shape == (3, 1, 1, 64, 64)
        assert not torch.equal(on["targets"], off["targets"])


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
