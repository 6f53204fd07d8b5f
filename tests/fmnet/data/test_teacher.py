"""The ``teacher`` dataset: classic-pipeline labels of real-style sequences, split by frame range, cached."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch

import fmgeo
import fmnet.data.teacher as teacher_mod
from fmnet.data import GeneratorConfig, SyntheticDataset, check_sample, make_dataset
from fmnet.data.teacher import TeacherDataset
from fmnet.io.images import write_image

SIZE = (96, 64)
# frames 0-2 and 4-6 are rendered views of one scene, frame 3 is blank (the teacher cannot match it)
BLANK = 3
VAL_FRACTION = 2 / 7  # 7 frames: training frames 0-4, validation frames 5-6
TEACHER = {"min_inliers": 15, "num_planes": 24, "min_depth_fraction": 0.02}


@pytest.fixture(scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def frames(tmp_path_factory, one_thread):
    """A ``folder`` sequence of 7 frames (images/, poses.txt, K.txt) and its ground-truth camera-to-world poses."""
    cfg = GeneratorConfig(size=(160, 128), num_views=6, num_textures=8, texture_size=128, shadow_map_size=256)
    s = SyntheticDataset(length=1, num_views=6, size=(160, 128), config=cfg, seed=3)[0]
    imgs = torch.cat([s["source"][None], s["targets"]])
    c2w = torch.cat([torch.eye(4, dtype=torch.float64)[None], torch.linalg.inv(s["T_tgt_src"].double())])
    imgs = torch.cat([imgs[:BLANK], torch.full_like(imgs[:1], 0.5), imgs[BLANK:]])
    c2w = torch.cat([c2w[:BLANK], c2w[BLANK - 1:BLANK], c2w[BLANK:]])
    root = tmp_path_factory.mktemp("teacher_data")
    seq = root / "seq"
    (seq / "images").mkdir(parents=True)
    for i, im in enumerate(imgs):
        write_image(seq / "images" / f"{i:03d}.png", (im.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
    np.savetxt(seq / "poses.txt", c2w.reshape(-1, 16).numpy())
    np.savetxt(seq / "K.txt", s["K"].double().numpy())
    return root, c2w


def _sources():
    return [{"name": "seq", "format": "folder", "path": "seq", "options": {"gap": 1}}]


def _with_copy(name, **extra):
    """The sequence source and a second source over the same frames, with other settings."""
    return _sources() + [dict(_sources()[0], name=name, **extra)]


def _train(root, cache, **kw):
    return make_dataset("teacher", root, num_views=2, size=SIZE, sources=_sources(), split="train",
                        val_fraction=VAL_FRACTION, teacher=TEACHER, cache_dir=cache, progress=False, **kw)


@pytest.fixture(scope="module")
def train_set(frames, tmp_path_factory):
    root, _ = frames
    cache = tmp_path_factory.mktemp("teacher_cache")
    return _train(root, cache), cache


def _frame_indices(name: str) -> int:
    return int(name.rsplit("/", 1)[-1])


def test_failed_pairs_are_skipped_with_a_logged_reason(frames, tmp_path, one_thread, caplog):
    root, _ = frames
    with caplog.at_level(logging.INFO, logger="fmnet.data.teacher"):
        ds = _train(root, tmp_path)
    skipped = dict(ds.skipped)
    # the two pairs with the blank frame, (2, 3) and (3, 4), have no matches
    assert {"seq:seq/2-3", "seq:seq/3-4"} <= set(skipped)
    assert all(reason.startswith("pose:") for label, reason in ds.skipped if "3" in label.split("/")[-1])
    assert "skipped seq:seq/2-3" in caplog.text
    assert len(ds) == 4 - len(skipped) and len(ds) >= 1
    for i in range(len(ds)):
        assert BLANK not in (_frame_indices(ds[i]["name"]), _frame_indices(ds[i]["name"]) + 1)


def test_split_by_frame_range_is_respected_and_recorded(frames, train_set):
    root, _ = frames
    ds, cache = train_set
    rec = ds.split_record["seq"]["sequences"]["seq"]
    assert rec["train_frames"] == [0, 5] and rec["val_frames"] == [5, 7] and rec["dropped"] == 1  # pair (4, 5)
    for i in range(len(ds)):
        assert _frame_indices(ds[i]["name"]) + 1 < 5
    val = make_dataset("teacher", root, num_views=2, size=SIZE, sources=_sources(), split="val",
                       val_fraction=VAL_FRACTION, cache_dir=cache, progress=False)
    assert val.labels == "ground_truth" and len(val) == 1
    assert _frame_indices(val[0]["name"]) == 5
    written = [json.loads(p.read_text()) for p in cache.glob("split_*.json")]
    assert {w["split"] for w in written} == {"train", "val"}


def test_samples_follow_the_contract_with_teacher_labels(frames, train_set):
    _, c2w = frames
    ds, _ = train_set
    for i in range(len(ds)):
        s = ds[i]
        check_sample(s)
        assert s["has_pose"] and s["has_depth"] and s["has_flow"]
        assert s["source"].shape == (3, SIZE[1], SIZE[0]) and s["flow"].shape == (1, 2, SIZE[1], SIZE[0])
        T = s["T_tgt_src"][0].double()
        assert abs(float(T[:3, 3].norm()) - 1) < 1e-5  # the teacher's unit translation
        valid = s["flow_valid"][0, 0] > 0
        assert 0.02 < float(valid.float().mean()) and bool((s["depth"][0][valid] > 0).all())
        flow = fmgeo.rigid_flow(s["depth"][None].double(), s["K"][None].double(), T[None, :3, :3], T[None, :3, 3])
        assert torch.allclose(flow[0][:, valid].float(), s["flow"][0][:, valid], atol=1e-3)
        # the teacher's pose is close to the truth
        j = _frame_indices(s["name"])
        T_gt = torch.linalg.inv(c2w[j + 1]) @ c2w[j]
        assert float(fmgeo.rotation_error_deg(T[None, :3, :3], T_gt[None, :3, :3])) < 2.0
        assert float(fmgeo.translation_error_deg(T[None, :3, 3], T_gt[None, :3, 3])) < 10.0


def test_the_cache_is_reused(frames, train_set, monkeypatch):
    root, _ = frames
    ds, cache = train_set

    def fail(*a, **k):
        raise AssertionError("the teacher ran although every pair is cached")

    monkeypatch.setattr(teacher_mod, "teach_pair", fail)
    again = _train(root, cache)
    assert len(again) == len(ds) and again.skipped == ds.skipped
    for i in range(len(ds)):
        a, b = ds[i], again[i]
        assert torch.equal(a["T_tgt_src"], b["T_tgt_src"]) and torch.equal(a["depth"], b["depth"])


def test_another_teacher_config_is_another_cache_entry(frames, train_set, monkeypatch):
    root, _ = frames
    _, cache = train_set
    calls = []

    def fake(*a, **k):
        calls.append(1)
        return {"ok": False, "reason": "pose: fake", "R": np.eye(3), "t": np.zeros(3),
                "depth": np.zeros(SIZE[::-1], np.float32), "num_inliers": 0, "depth_fraction": 0.0}

    monkeypatch.setattr(teacher_mod, "teach_pair", fake)
    with pytest.raises(ValueError, match="no train samples"):
        make_dataset("teacher", root, num_views=2, size=SIZE, sources=_sources(), val_fraction=VAL_FRACTION,
                     teacher=dict(TEACHER, num_planes=16), cache_dir=cache, progress=False)
    assert len(calls) == 4


def test_mixing_generated_scenes(frames, train_set):
    root, _ = frames
    ds, cache = train_set
    mixed = _train(root, cache, mix={"share": 0.5, "options": {"length": 6, "preset": "default", "seed": 1}})
    assert len(mixed) == 12
    names = [mixed[i]["name"] for i in (0, 11)]
    assert names[0].startswith("teacher:") and not names[1].startswith("teacher:")


def test_a_source_can_take_its_own_labels(frames, train_set):
    root, c2w = frames
    _, cache = train_set
    sources = _with_copy("truth", labels="ground_truth")
    ds = make_dataset("teacher", root, num_views=2, size=SIZE, sources=sources, split="train",
                      val_fraction=VAL_FRACTION, teacher=TEACHER, cache_dir=cache, progress=False)
    assert ds.labels == "teacher"
    assert ds.split_record["seq"]["labels"] == "teacher" and ds.split_record["truth"]["labels"] == "ground_truth"
    # the ground-truth source keeps the pairs the teacher cannot label (the blank frame's), with the true poses
    truth = [ds[i] for i in range(len(ds)) if not ds[i]["name"].startswith("teacher:")]
    taught = [ds[i] for i in range(len(ds)) if ds[i]["name"].startswith("teacher:")]
    assert len(truth) == 4 and len(taught) == len(ds) - 4 >= 1
    for s in truth:
        check_sample(s)
        j = _frame_indices(s["name"])
        T_gt = torch.linalg.inv(c2w[j + 1]) @ c2w[j]
        assert torch.allclose(s["T_tgt_src"][0].double(), T_gt, atol=1e-4)
    with pytest.raises(ValueError, match="source 'truth': labels must be"):
        make_dataset("teacher", root, num_views=2, size=SIZE, sources=[dict(sources[1], labels="gt")],
                     cache_dir=cache, progress=False)
    # more views need every source on the ground truth
    with pytest.raises(ValueError, match="num_views must be 2 .*source 'seq'"):
        TeacherDataset(root, num_views=3, size=SIZE, sources=sources, labels=None, cache_dir=cache)
    multi = TeacherDataset(root, num_views=3, size=SIZE, sources=[sources[1]], val_fraction=VAL_FRACTION,
                           cache_dir=cache, progress=False)
    assert multi[0]["targets"].shape[0] == 2


def test_bad_options_are_clear_errors(frames, tmp_path):
    root, _ = frames
    with pytest.raises(ValueError, match="num_views must be 2"):
        TeacherDataset(root, num_views=3, size=SIZE, sources=_sources(), cache_dir=tmp_path)
    with pytest.raises(ValueError, match="unknown option"):
        TeacherDataset(root, size=SIZE, sources=_sources(), teacher={"planes": 3}, cache_dir=tmp_path)
    with pytest.raises(ValueError, match="unknown source"):
        TeacherDataset(root, size=SIZE, sources=_sources(), only=["nope"], cache_dir=tmp_path)
    with pytest.raises(FileNotFoundError, match="data root"):
        TeacherDataset(tmp_path / "missing", size=SIZE, cache_dir=tmp_path)


def test_a_source_size_and_generated_sizes_give_items_of_several_sizes(frames, train_set):
    root, _ = frames
    _, cache = train_set
    sources = _with_copy("wide", size="128x32")
    ds = make_dataset("teacher", root, num_views=2, size=SIZE, sources=sources, split="train",
                      val_fraction=VAL_FRACTION, teacher=TEACHER, cache_dir=cache, progress=False,
                      mix={"share": 0.5, "options": {"length": 4, "preset": "default", "seed": 1},
                           "sizes": ["96x64", "64x32"]})
    assert ds.sizes == [(64, 32), (96, 64), (128, 32)]
    seen = set()
    for i in range(len(ds)):
        s = ds[i]
        W, H = ds.size_of(i)
        assert tuple(s["source"].shape[-2:]) == (H, W), i
        check_sample(s)
        seen.add((W, H, s["name"].startswith("teacher:")))
    # the wide source is labelled at its own size (its own cache entries), the generated parts at theirs
    assert {(128, 32, True), (96, 64, True), (96, 64, False), (64, 32, False)} <= seen
    assert ds.split_record["wide"]["size"] == [128, 32]


def test_bad_sizes_are_clear_errors(frames, tmp_path):
    root, _ = frames
    bad = _sources()
    bad[0]["size"] = "100x64"
    with pytest.raises(ValueError, match="source 'seq': size: .*multiples of 32"):
        TeacherDataset(root, size=SIZE, sources=bad, cache_dir=tmp_path, teacher=TEACHER, progress=False)
    with pytest.raises(ValueError, match=r"mix.sizes\[0\]: expected a size"):
        TeacherDataset(root, size=SIZE, sources=_sources(), cache_dir=tmp_path, teacher=TEACHER, progress=False,
                       mix={"share": 0.5, "options": {"length": 2}, "sizes": ["wide"]})
