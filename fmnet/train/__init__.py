"""Training of the FMD networks: staged schedule, configs, checkpoints and resume, logs, DDP, export.

Example:
    >>> from fmnet.train import load_config, train
    >>> cfg = load_config("fmnet/configs/cpu_small.toml", ["stages.flow.steps=100"])
    >>> result = train(cfg, "runs/try")
"""

from fmnet.extras import require_extra

require_extra("cli", "fmnet.train")  # TensorBoard (the rest of [train]) is checked when logging to it

from fmnet.train.checkpoint import (atomic_torch_save, capture_rng_state, latest_checkpoint, load_checkpoint,
                                    restore_rng_state, strip_module_prefix)
from fmnet.train.config import (STAGES, AugmentSection, ConfigError, DataSection, LogSection, ModelSection,
                                OptimSection, StageConfig, TrainConfig, ValSection, apply_overrides,
                                config_from_dict, config_to_dict, load_config, parse_size, stage_optim_section)
from fmnet.train.data import (SizeGroupedBatches, StreamSampler, augment_images, build_dataset, check_data_path, make_loader,
                              derotate_targets, perturb_pose, prepare_batch, step_generator)
from fmnet.train.distributed import DistInfo, cleanup_distributed, init_distributed
from fmnet.train.export import average_weights, export_run, load_any_model, sha256_of
from fmnet.train.logger import TRAIN_COLUMNS, VAL_COLUMNS, CsvLog, TrainLogger
from fmnet.train.loop import TrainResult, check_data, model_from_config, resolve_amp, train
from fmnet.train.objective import normalized_depth, stage_loss, step_metrics
from fmnet.train.schedule import lr_factor, scheduler_from_stage
from fmnet.train.visualize import colorize_flow, colorize_scalar, training_panel, write_png
from fmnet.train.widen import sample_index_map, widen_search_state

__all__ = [
    # config
    "STAGES", "ConfigError", "TrainConfig", "ModelSection", "DataSection", "ValSection", "AugmentSection",
    "OptimSection", "LogSection", "StageConfig", "parse_size", "config_from_dict", "config_to_dict",
    "load_config", "apply_overrides", "stage_optim_section",
    # loop
    "train", "TrainResult", "check_data", "model_from_config", "resolve_amp",
    # data
    "StreamSampler", "SizeGroupedBatches", "check_data_path", "build_dataset", "make_loader", "step_generator", "prepare_batch", "augment_images",
    "perturb_pose", "derotate_targets",
    # warm starts
    "widen_search_state", "sample_index_map",
    # losses
    "stage_loss", "step_metrics", "normalized_depth",
    # schedule
    "lr_factor", "scheduler_from_stage",
    # checkpoints
    "atomic_torch_save", "load_checkpoint", "latest_checkpoint", "capture_rng_state", "restore_rng_state",
    "strip_module_prefix",
    # export
    "export_run", "average_weights", "load_any_model", "sha256_of",
    # logs
    "TrainLogger", "CsvLog", "TRAIN_COLUMNS", "VAL_COLUMNS", "colorize_flow", "colorize_scalar",
    "training_panel", "write_png",
    # distributed
    "DistInfo", "init_distributed", "cleanup_distributed",
]
