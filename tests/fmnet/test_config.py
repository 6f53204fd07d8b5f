"""Tests of fmnet.config: paper defaults, presets, freezing and the dict round trip."""

from __future__ import annotations

import dataclasses
import json

import pytest

from fmnet.config import PRESETS, DepthConfig, FlowMotionConfig, FMDConfig


class TestFlowMotionConfig:
    def test_paper_defaults(self):
        c = FlowMotionConfig()
        assert c.pyramid_channels == (16, 32, 64, 96, 128)
        assert c.estimator_channels[0] == (128, 96, 64, 32, 32)
        assert c.estimator_channels[3] == (96, 64, 64, 32, 32)
        assert c.estimator_channels[4] == (64, 64, 64, 32, 32)
        samples = [(2 * h + 1) * (2 * v + 1) for h, v in zip(c.h_max, c.v_max)]
        assert samples == [81, 81, 81, 45, 21], f"samples per level 5..1: {samples}"
        assert c.pose_levels == (3, 2, 1)
        assert c.pose_feature_channels == 32
        assert c.pose_fc_channels[-1] == 256

    def test_frozen(self):
        with pytest.raises(dataclasses.FrozenInstanceError):
            FlowMotionConfig().window_radius = 3  # type: ignore[misc]

    @pytest.mark.parametrize("kw", [dict(h_max=(4, 4, 4, 4)), dict(pose_levels=(3, 2)), dict(pose_levels=(1, 2)),
                                    dict(estimator_channels=((1, 2),) * 5), dict(window_radius=-1)])
    def test_bad(self, kw):
        with pytest.raises(ValueError, match="FlowMotionConfig"):
            FlowMotionConfig(**kw)


class TestDepthConfig:
    def test_paper_defaults(self):
        assert DepthConfig().encoder_channels == (64, 128, 256, 512, 512)
        assert DepthConfig().feature_channels == 32

    @pytest.mark.parametrize("kw", [dict(encoder_channels=(1, 2)), dict(decoder_channels=(1,)),
                                    dict(max_log_depth=0.0)])
    def test_bad(self, kw):
        with pytest.raises(ValueError, match="DepthConfig"):
            DepthConfig(**kw)


class TestFMDConfig:
    def test_defaults_are_paper(self):
        c = FMDConfig()
        assert c == FMDConfig.paper()
        assert c.joint and c.tri and c.preset == "paper"
        assert c.pose_levels == (3, 2, 1)
        assert FMDConfig(joint=False).pose_levels == (1,)

    def test_defaults_not_shared_mutably(self):
        a, b = FMDConfig(), FMDConfig()
        assert a == b and a.flow == b.flow
        with pytest.raises(dataclasses.FrozenInstanceError):
            a.joint = False  # type: ignore[misc]

    def test_small_is_about_half(self):
        p, s = FMDConfig(), FMDConfig.small()
        assert s.preset == "small"
        for a, b in zip(p.flow.pyramid_channels, s.flow.pyramid_channels):
            assert b * 2 == a, f"pyramid: paper {a} vs small {b}"
        for a, b in zip(p.depth.encoder_channels, s.depth.encoder_channels):
            assert b * 2 == a, f"depth encoder: paper {a} vs small {b}"
        assert s.flow.h_max == p.flow.h_max and s.flow.v_max == p.flow.v_max

    @pytest.mark.parametrize("name", sorted(PRESETS))
    @pytest.mark.parametrize("joint,tri", [(True, True), (False, True), (True, False)])
    def test_dict_round_trip(self, name, joint, tri):
        c = PRESETS[name](joint=joint, tri=tri)
        d = json.loads(json.dumps(c.to_dict()))  # survives JSON
        assert d["preset"] == name
        back = FMDConfig.from_dict(d)
        assert back == c, f"round trip changed the config: {back} != {c}"
        assert isinstance(back.flow.estimator_channels[0], tuple)

    def test_replace(self):
        c = FMDConfig.small().replace(joint=False)
        assert not c.joint and c.preset == "small" and FMDConfig.small().joint

    def test_from_dict_missing_keys_take_defaults(self):
        assert FMDConfig.from_dict({"joint": False}) == FMDConfig(joint=False)

    @pytest.mark.parametrize("d,match", [({"jiont": True}, "unknown keys"),
                                         ({"flow": {"pyramid": 1}}, r"config\['flow'\]: unknown"),
                                         ({"depth": 3}, "expected a dict"), ([1, 2], "expected a dict")])
    def test_from_dict_bad(self, d, match):
        with pytest.raises(ValueError, match=match):
            FMDConfig.from_dict(d)  # type: ignore[arg-type]


def test_pose_max_points_validated_and_used():
    import pytest

    from fmnet import FlowMotionConfig, FMDConfig, FlowMotionNet

    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="pose_max_points"):
            FlowMotionConfig(pose_max_points=bad)
    cfg = FMDConfig.small()
    cfg = cfg.replace(flow=cfg.flow.__class__(**{**cfg.flow.__dict__, "pose_solver": "essential",
                                                  "pose_max_points": 512}))
    heads = FlowMotionNet(cfg).pose_heads.values()
    assert all(h.max_points == 512 for h in heads)
