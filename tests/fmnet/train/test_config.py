"""Training config: TOML parsing, validation errors that name the key, typed overrides, the shipped configs."""

from __future__ import annotations

from pathlib import Path

import pytest

from fmnet.train import (ConfigError, StageConfig, TrainConfig, apply_overrides, config_from_dict, config_to_dict,
                         load_config, parse_size, stage_optim_section)

CONFIGS = Path(__file__).resolve().parents[3] / "fmnet" / "configs"
EXPERIMENT_CONFIGS = Path(__file__).resolve().parents[3] / "experiments" / "configs"  # the runs' one-off configs


class TestParseSize:
    @pytest.mark.parametrize("value, expected", [("320x256", (320, 256)), ("64X32", (64, 32)), ((96, 64), (96, 64))])
    def test_valid(self, value, expected):
        assert parse_size(value) == expected

    @pytest.mark.parametrize("value", ["320", "axb", "0x64", (1, 2, 3), 5])
    def test_invalid(self, value):
        with pytest.raises(ConfigError, match="size"):
            parse_size(value)


class TestConfigFromDict:
    def test_defaults(self):
        cfg = config_from_dict({})
        assert cfg == TrainConfig(), "an empty config must equal the defaults"
        assert cfg.size == (256, 192) and cfg.total_steps == StageConfig().steps

    def test_round_trip(self):
        d = {"seed": 3, "data": {"size": "128x96", "options": {"seed": 4}},
             "stages": [{"name": "flow", "steps": 5}, {"name": "fusion", "steps": 2, "max_views": 4}]}
        cfg = config_from_dict(d)
        assert config_from_dict(config_to_dict(cfg)) == cfg
        assert cfg.stages[1].max_views == 4 and cfg.data.options == {"seed": 4}

    def test_int_accepted_as_float(self):
        assert config_from_dict({"optim": {"lr": 1}}).optim.lr == 1.0

    @pytest.mark.parametrize("d, match", [
        ({"optim": {"lrr": 1e-4}}, r"unknown key optim\.lrr"),
        ({"bogus": 1}, "unknown top-level key bogus"),
        ({"stages": [{"name": "flow", "stepz": 3}]}, r"unknown key stages\.0\.stepz"),
    ])
    def test_unknown_key(self, d, match):
        with pytest.raises(ConfigError, match=match):
            config_from_dict(d)

    @pytest.mark.parametrize("d, match", [
        ({"optim": {"lr": "fast"}}, r"optim\.lr: expected float, got str"),
        ({"optim": {"batch_size": 2.5}}, r"optim\.batch_size: expected int, got float"),
        ({"log": {"tensorboard": 1}}, r"log\.tensorboard: expected bool, got int"),
        ({"data": "x"}, "data: expected a table"),
        ({"stages": {"name": "flow"}}, "stages: expected an array of tables"),
    ])
    def test_wrong_type(self, d, match):
        with pytest.raises(ConfigError, match=match):
            config_from_dict(d)

    @pytest.mark.parametrize("d, match", [
        ({"data": {"size": "100x64"}}, "multiples of 32"),
        ({"data": {"format": "kitty"}}, "data.format"),
        ({"stages": [{"name": "warp"}]}, r"stages\.0\.name"),
        ({"stages": [{"name": "flow", "max_views": 4}]}, "trains on pairs"),
        ({"stages": [{"name": "fusion", "min_views": 5, "max_views": 3}]}, "min_views <= max_views"),
        ({"stages": [{"name": "flow", "val_metric": "l1_rel"}]}, "has no depth"),
        ({"stages": [{"name": "flow", "steps": 5, "warmup": 9}]}, "warmup"),
        ({"stages": []}, "at least one"),
        ({"optim": {"known_pose_prob": 1.5}}, "known_pose_prob"),
        ({"optim": {"derotate_prob": -0.1}}, "derotate_prob"),
        ({"optim": {"derotate_noise_deg": -1.0}}, "derotate_noise_deg"),
        ({"optim": {"amp": "int8"}}, "optim.amp"),
        ({"stages": [{"name": "flow", "pose_noise_trans_deg": 200.0}]}, r"stages\.0\.pose_noise_trans_deg"),
        ({"stages": [{"name": "flow", "pose_noise_rot_deg": float("nan")}]}, r"stages\.0\.pose_noise_rot_deg"),
    ])
    def test_bad_values(self, d, match):
        with pytest.raises(ConfigError, match=match):
            config_from_dict(d)


class TestStageOptim:
    def test_stage_overrides_known_poses_and_their_noise(self):
        cfg = config_from_dict({"optim": {"known_pose_prob": 0.25, "pose_noise_trans_deg": 3.0},
                                "stages": [{"name": "flow", "known_pose_prob": 0.5, "pose_noise_trans_deg": 15.0},
                                           {"name": "depth"}]})
        flow, depth = (stage_optim_section(cfg.optim, s) for s in cfg.stages)
        assert (flow.known_pose_prob, flow.pose_noise_trans_deg, flow.pose_noise_rot_deg) == (0.5, 15.0, 1.0)
        assert depth == cfg.optim and cfg.optim.pose_noise_trans_deg == 3.0, "the run's optim section was changed"


def test_model_project_flow_reaches_the_network():
    from fmnet.train import model_from_config

    assert model_from_config(config_from_dict({})).config.flow.project_flow is True
    model = model_from_config(config_from_dict({"model": {"project_flow": False}}))
    assert model.config.flow.project_flow is False


def test_model_init_accepts_other_parameter_free_settings(tmp_path, caplog):
    """model.init loads a checkpoint that differs only in settings without parameters; the run's are kept."""
    import logging

    from fmnet.train import model_from_config

    base = {"pose_solver": "essential", "depth_anchor": "triangulation", "pose_refine_steps": 8}
    path = tmp_path / "init.pt"
    model_from_config(config_from_dict({"model": base})).save(path)
    with caplog.at_level(logging.INFO, logger="fmnet.checkpoint"):
        model = model_from_config(config_from_dict({"model": {**base, "init": str(path), "project_flow": False,
                                                              "pose_refine_steps": 2, "pose_passes": 2}}))
    assert model.config.flow.project_flow is False and model.config.flow.pose_refine_steps == 2
    assert model.config.flow.pose_passes == 2
    assert "flow.project_flow: True != False" in caplog.text and "flow.pose_refine_steps: 8 != 2" in caplog.text
    with pytest.raises(ValueError, match="depth.anchor"):  # a setting with parameters still has to match
        model_from_config(config_from_dict({"model": {**base, "init": str(path), "depth_anchor": "none"}}))


def test_pose_passes_is_checked():
    with pytest.raises(ConfigError, match="model.pose_passes"):
        config_from_dict({"model": {"pose_passes": 0}})


class TestApplyOverrides:
    def test_typed_by_schema(self):
        cfg = apply_overrides(config_from_dict({"stages": [{"name": "flow"}, {"name": "depth"}]}),
                              ["optim.lr=2e-4", "optim.batch_size=3", "log.tensorboard=false", "seed=7",
                               "stages.depth.steps=11", "stages.0.lr=1e-3", "data.options.seed=9",
                               "data.size=128x96", "optim.betas=[0.8, 0.9]"])
        assert cfg.optim.lr == 2e-4 and isinstance(cfg.optim.batch_size, int) and cfg.optim.batch_size == 3
        assert cfg.log.tensorboard is False and cfg.seed == 7
        assert cfg.stages[1].steps == 11 and cfg.stages[0].lr == 1e-3
        assert cfg.data.options == {"seed": 9} and cfg.size == (128, 96) and cfg.optim.betas == (0.8, 0.9)

    def test_does_not_mutate(self):
        cfg = config_from_dict({})
        apply_overrides(cfg, ["data.options.seed=1"])
        assert cfg.data.options == {}, "overrides mutated the original config"

    @pytest.mark.parametrize("item, match", [
        ("optim.lr", "expected KEY=VALUE"),
        ("optim.lr=abc", r"optim\.lr: expected float"),
        ("optim.batch=3", r"unknown key optim\.batch"),
        ("nosuch.lr=1", "unknown section"),
        ("stages.joint.steps=3", "no stage 'joint'"),
        ("stages.0.nope=3", "unknown stage key"),
        ("log.tensorboard=maybe", "expected bool"),
        ("lr=1", "unknown key"),
    ])
    def test_bad_override(self, item, match):
        with pytest.raises(ConfigError, match=match):
            apply_overrides(config_from_dict({"stages": [{"name": "flow"}]}), [item])


class TestLoadConfig:
    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="config"):
            load_config(tmp_path / "nope.toml")

    def test_invalid_toml(self, tmp_path):
        p = tmp_path / "bad.toml"
        p.write_text("[optim\nlr = ")
        with pytest.raises(ConfigError, match="not valid TOML"):
            load_config(p)

    @pytest.mark.parametrize("name", sorted(p.name for p in CONFIGS.glob("*.toml")))
    def test_shipped_configs_are_valid(self, name):
        """Every shipped config loads; those a user trains from scratch need no data (generated scenes), while the
        recipe of the shipped weights may train on the real frames its record names."""
        import json

        cfg = load_config(CONFIGS / name)
        record = json.loads((CONFIGS.parent / "weights" / "fmd_default.json").read_text())
        recipe = Path(record.get("recipe") or record["command"].split("--config ", 1)[1].split()[0]).name
        assert cfg.total_steps > 0
        if name != recipe:
            assert cfg.data.format == "synthetic", f"{name}: the configs other than the recipe train on generated data"

    def test_only_the_configs_a_user_needs_ship(self):
        """The package ships the from-scratch recipe, the paper's GPU config and the recipe of the shipped weights
        (the config its record names); the runs' one-off configs live in experiments/configs (not installed)."""
        import json

        record = json.loads((CONFIGS.parent / "weights" / "fmd_default.json").read_text())
        recipe = record.get("recipe") or record["command"].split("--config ", 1)[1].split()[0]
        assert (CONFIGS.parents[1] / recipe).is_file(), recipe
        assert sorted(p.name for p in CONFIGS.glob("*.toml")) == sorted({"cpu_small.toml", "default.toml",
                                                                        Path(recipe).name})
        old_runs = sorted(p.name for p in (CONFIGS.parent / "weights").glob("run*_*"))
        assert not old_runs, f"old runs' records belong in experiments/runs: {old_runs}"

    @pytest.mark.parametrize("name", sorted(p.name for p in EXPERIMENT_CONFIGS.glob("*.toml")))
    def test_experiment_configs_are_valid(self, name):
        """The configs of the earlier runs (docs/experiments.md) still load, so their commands still run."""
        assert load_config(EXPERIMENT_CONFIGS / name).total_steps > 0
