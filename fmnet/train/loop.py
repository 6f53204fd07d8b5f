"""The training loop: stages in order, checkpoints, resume, validation, logs and DDP.

Run folder layout (``OUT``)::

    OUT/resolved.json                     the resolved config (also inside every checkpoint)
    OUT/checkpoints/last.pt               training checkpoint (model, optimiser, scheduler, RNG, data position)
    OUT/checkpoints/best.pt               FMD.save file of the best validation of the current/last stage
    OUT/train.csv, OUT/val.csv            training curve and validation rows
    OUT/tb/                               TensorBoard scalars
    OUT/images/step_XXXXXXX.png           source | flow | depth | error panels

A run is resumable at any checkpoint: the next batches, augmentation and known-pose draws depend only on the
step and the data position (see ``fmnet.train.data``), which the checkpoint stores with all RNG states.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from fmnet.checkpoint import PARAMETER_FREE_FIELDS, load_into, read_checkpoint, torch_load_file
from fmnet.config import FMDConfig
from fmnet.evaluate import FMDMethod, evaluate
from fmnet.model import FMD
from fmnet.train.checkpoint import (CHECKPOINT_VERSION, capture_rng_state, latest_checkpoint,
                                    load_latest_checkpoint, restore_rng_state, save_training_checkpoint,
                                    strip_module_prefix)
from fmnet.train.config import (ConfigError, StageConfig, TrainConfig, config_from_dict, config_to_dict, parse_size,
                                stage_optim_section)
from fmnet.train.data import (SizeGroupedBatches, StreamSampler, build_dataset, check_data_path, make_loader,
                              prepare_batch, step_generator)
from fmnet.train.export import export_run
from fmnet.train.distributed import DistInfo, cleanup_distributed, init_distributed
from fmnet.train.logger import VAL_COLUMNS, CsvLog, TrainLogger
from fmnet.train.objective import stage_loss, step_metrics
from fmnet.train.schedule import scheduler_from_stage
from fmnet.train.visualize import training_panel, write_png
from fmnet.train.widen import widen_search_state

__all__ = ["TrainResult", "model_from_config", "check_data", "resolve_amp", "train"]

log = logging.getLogger(__name__)

_MAX_BAD_STEPS = 20


@dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes:
        model: the trained (bare, unwrapped) model.
        step: global steps done.
        last_val: the last validation row (metric -> value), empty if none ran.
        best: ``{"stage", "metric", "value", "step"}`` of the best checkpoint of the last stage, or empty.
        out_dir: the run folder.
        exported: path of the exported weights, if any.
    """

    model: nn.Module
    step: int
    last_val: dict[str, Any] = field(default_factory=dict)
    best: dict[str, Any] = field(default_factory=dict)
    out_dir: Path = Path(".")
    exported: Path | None = None


def model_from_config(cfg: TrainConfig) -> FMD:
    """The FMD of ``cfg.model`` (preset, ablation switches), initialised from ``cfg.model.init`` if set."""
    base = FMDConfig.small() if cfg.model.preset == "small" else FMDConfig.paper()
    base = base.replace(joint=cfg.model.joint, tri=cfg.model.tri,
                        flow=dataclasses.replace(base.flow, pose_solver=cfg.model.pose_solver,
                                                 pose_refine_steps=cfg.model.pose_refine_steps,
                                                 project_flow=cfg.model.project_flow,
                                                 pose_passes=cfg.model.pose_passes,
                                                 h_max=tuple(cfg.model.h_max) or base.flow.h_max,
                                                 v_max=tuple(cfg.model.v_max) or base.flow.v_max),
                        depth=dataclasses.replace(base.depth, anchor=cfg.model.depth_anchor))
    model = FMD(base)
    if cfg.model.init:
        path = Path(cfg.model.init)
        if not path.is_file():
            raise FileNotFoundError(f"model.init: checkpoint not found: {path}")
        ckpt = torch_load_file(path, "model.init checkpoint")
        if isinstance(ckpt, dict) and ckpt.get("kind") == "fmd-train":
            state, saved_cfg = ckpt["model"], ckpt.get("model_config") or {}
        else:
            ckpt = read_checkpoint(path)
            state, saved_cfg = ckpt["state_dict"], ckpt.get("config") or {}
        if cfg.model.init_partial:
            warm_start(model, state)
            old_anchor = (saved_cfg.get("depth") or {}).get("anchor", "none")
            if model.config.depth.anchor != "none" and old_anchor == "none":
                model.depth_net.decoder.reset_outputs()  # residual outputs start at 0 (= the anchor)
        elif isinstance(ckpt, dict) and ckpt.get("kind") == "fmd-train":
            if saved_cfg:  # a training checkpoint of narrower search ranges is widened as a weights file is
                state = _widened({"state_dict": state, "config": saved_cfg}, model.config)["state_dict"]
            model.load_state_dict(state, strict=True)
        else:  # the run's settings without parameters (e.g. project_flow) may differ from the init's
            load_into(model, _widened(ckpt, model.config), ignore_fields=PARAMETER_FREE_FIELDS)
    return model


def _widened(ckpt: dict, config: FMDConfig) -> dict:
    """``ckpt`` with its weights widened to ``config``'s epipolar search ranges where those are wider
    (``model.h_max`` / ``model.v_max``; :func:`fmnet.train.widen.widen_search_state`), else ``ckpt`` itself."""
    old = FMDConfig.from_dict(ckpt["config"])
    if (old.flow.h_max, old.flow.v_max) == (config.flow.h_max, config.flow.v_max):
        return ckpt
    # the init's own settings, with only the ranges changed: load_into then checks everything else as before
    wide = old.replace(flow=dataclasses.replace(old.flow, h_max=config.flow.h_max, v_max=config.flow.v_max))
    return {**ckpt, "state_dict": widen_search_state(ckpt["state_dict"], old, wide), "config": wide.to_dict()}


def warm_start(model: nn.Module, state: dict[str, torch.Tensor]) -> dict[str, list[str]]:
    """Copy the weights of another configuration's state_dict where they fit (``model.init_partial``).

    Same-shape tensors are copied; a weight whose input channels grew (dim 1) gets the old weights in its first
    channels and zeros in the new ones, so the warm-started layer computes what it did before; the rest keep their
    fresh initialisation.

    Returns:
        ``{"copied": [...], "grown": [...], "fresh": [...], "unused": [...]}`` key lists (also logged).
    """
    own = model.state_dict()
    report: dict[str, list[str]] = {"copied": [], "grown": [], "fresh": [], "unused": sorted(set(state) - set(own))}
    with torch.no_grad():
        for k, v in own.items():
            src = state.get(k)
            if src is not None and src.shape == v.shape:
                v.copy_(src.to(v.dtype))
                report["copied"].append(k)
            elif (src is not None and src.dim() == v.dim() >= 2 and src.shape[0] == v.shape[0]
                  and src.shape[2:] == v.shape[2:] and src.shape[1] < v.shape[1]):
                v.zero_()
                v[:, :src.shape[1]].copy_(src.to(v.dtype))
                report["grown"].append(k)
            else:
                report["fresh"].append(k)
    log.info("model.init (partial): %d tensors copied, %d grown (%s), %d fresh (%s), %d unused",
             len(report["copied"]), len(report["grown"]), ", ".join(report["grown"]) or "-",
             len(report["fresh"]), ", ".join(report["fresh"][:8]) + (" ..." if len(report["fresh"]) > 8 else ""),
             len(report["unused"]))
    return report


class _CachedSubset:
    """The first ``n`` samples of a dataset, loaded on first use and kept in memory (validation)."""

    def __init__(self, dataset: Any, n: int) -> None:
        self.dataset, self.n, self._items = dataset, n, None

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Any:
        if self._items is None:
            self._items = [self.dataset[j] for j in range(self.n)]
        return self._items[i]


def _default_metric(stage: StageConfig) -> str:
    return stage.val_metric or ("epe" if stage.name == "flow" else "l1_rel")


def check_data(cfg: TrainConfig, world: int = 1) -> tuple[dict[int, Any], dict[int, Any]]:
    """Builds every dataset the run needs and checks sizes, before any training step.

    Returns:
        ``(train_sets, val_sets)`` keyed by number of views.

    Raises:
        FileNotFoundError: a data path does not exist.
        ConfigError: a batch (times the number of processes) is larger than the data, or ``val.samples`` is
            larger than the validation data.
    """
    size = cfg.size
    check_data_path(cfg.data.format, cfg.data.path, "data")
    if cfg.val.samples > 0:
        check_data_path(cfg.val.format, cfg.val.path, "val")
    train_sets: dict[int, Any] = {}
    val_sets: dict[int, Any] = {}
    for i, stage in enumerate(cfg.stages):
        v = stage.max_views
        if v not in train_sets:
            train_sets[v] = build_dataset(cfg.data.format, cfg.data.path, v, size, cfg.data.options, "data")
        need = cfg.stage_batch_size(stage) * world
        if len(train_sets[v]) < need:
            raise ConfigError(f"stages.{i} ({stage.name}): batch size {cfg.stage_batch_size(stage)}"
                              f"{f' x {world} processes' if world > 1 else ''} is larger than the data "
                              f"({len(train_sets[v])} samples with {v} views)")
        if cfg.val.samples > 0 and v not in val_sets:
            ds = build_dataset(cfg.val.format, cfg.val.path, v, size, cfg.val.options, "val")
            if len(ds) < cfg.val.samples:
                raise ConfigError(f"val.samples={cfg.val.samples} is larger than the validation data "
                                  f"({len(ds)} samples with {v} views)")
            val_sets[v] = _CachedSubset(ds, cfg.val.samples)
    return train_sets, val_sets


def extra_val_sets(cfg: TrainConfig, views: list[int]) -> dict[tuple[str, int], Any]:
    """The ``val.extra`` sets (e.g. real data), keyed by ``(name, views)``; a set that cannot give a view count
    (too few frames) is left out with a warning."""
    sets: dict[tuple[str, int], Any] = {}
    for e in cfg.val.extra:
        name = e["name"]
        check_data_path(e["format"], e.get("path", ""), f"val.extra.{name}")
        for v in views:
            try:
                size = parse_size(e["size"], f"val.extra.{name}.size") if "size" in e else cfg.size
                ds = build_dataset(e["format"], e.get("path", ""), v, size, e.get("options", {}),
                                   f"val.extra.{name}")
            except (ValueError, ConfigError) as exc:
                log.warning("val.extra.%s: no %d-view samples (%s); left out", name, v, exc)
                continue
            n = min(int(e.get("samples", 8)), len(ds))
            if n == 0:
                log.warning("val.extra.%s: no %d-view samples; left out", name, v)
                continue
            sets[(name, v)] = _CachedSubset(ds, n)
    return sets


def _set_stage_trainable(model: FMD, stage: str) -> list[nn.Parameter]:
    train_flow = stage in ("flow", "joint")
    train_depth = stage in ("depth", "fusion", "joint")
    for p in model.flow_motion.parameters():
        p.requires_grad_(train_flow)
    for p in model.depth_net.parameters():
        p.requires_grad_(train_depth)
    model.train()
    if not train_flow:
        model.flow_motion.eval()
    return [p for p in model.parameters() if p.requires_grad]


def _forward_stage(stage: str) -> str:
    return {"flow": "flow", "depth": "depth", "fusion": "depth", "joint": "all"}[stage]


def resolve_amp(amp: str, device: torch.device | str) -> str:
    """What ``optim.amp`` runs on ``device``: ``"none"``, ``"bf16"`` or ``"fp16"``.

    ``"auto"`` is bf16 where the device runs it natively (:func:`fmnet.precision.bf16_native`: a CPU with AMX or
    AVX-512 bf16 units, a CUDA GPU with bf16) and ``"none"`` elsewhere; ``"fp16"`` off CUDA is ``"none"``; an explicit
    ``"bf16"`` is kept everywhere (emulated, and far slower, where the hardware lacks it).
    """
    dev = torch.device(device)
    if amp == "auto":
        from fmnet.precision import bf16_native

        return "bf16" if bf16_native(dev)[0] else "none"
    if amp == "fp16" and dev.type != "cuda":
        return "none"
    return amp


def _autocast(cfg: TrainConfig, device: torch.device) -> contextlib.AbstractContextManager:
    """Autocast of the training forward for ``optim.amp`` (:func:`resolve_amp`): bf16 on CPU and CUDA, fp16 on
    CUDA (with the GradScaler); fp16 on a CPU trains in fp32 (warned once by :func:`_check_amp`)."""
    amp = resolve_amp(cfg.optim.amp, device)
    if amp == "none":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


def _check_amp(cfg: TrainConfig, device: torch.device) -> None:
    """Log what ``optim.amp`` does on this device (and warn where it cannot apply or is slow)."""
    amp = cfg.optim.amp
    if amp == "none":
        return
    from fmnet.precision import bf16_native

    ok, why = bf16_native(device)
    if amp == "auto":
        log.info("optim.amp = 'auto' on %s: %s (%s)", device.type, resolve_amp(amp, device), why)
        if ok:
            log.info("optim.amp: training forward under torch.autocast(bfloat16) on %s", device.type)
        return
    if amp == "fp16" and device.type != "cuda":
        log.warning("optim.amp = 'fp16' applies on CUDA only; training on %s in fp32 (use 'bf16' or 'auto' on a "
                    "CPU)", device.type)
        return
    if amp == "bf16" and not ok:
        log.warning("optim.amp = 'bf16' on %s: %s; bf16 runs emulated, which was measured 9.7x slower per "
                    "training step than 'none' on an AVX2-only CPU (docs/performance.md): use 'auto' or 'none'",
                    device.type, why)
        return
    log.info("optim.amp = %r: training forward under torch.autocast on %s%s", amp, device.type,
             " with the GradScaler" if amp == "fp16" else "")


def _validate(model: FMD, val_set: Any, device: torch.device) -> dict[str, Any]:
    # in fp32 whatever the CPU (predict's default is "auto"): the campaign's validation figures stay comparable
    # across machines and with those recorded before predict's default changed (2026-12-25)
    kept, model.default_precision = model.default_precision, "fp32"
    try:
        res = evaluate({"fmd": FMDMethod(model, device=device)}, val_set, progress=False)
    finally:
        model.default_precision = kept
    (entry,) = res["fmd"].values()
    row: dict[str, Any] = {"samples": entry["samples"], "failures": entry["failures"]}
    for k in ("rot_deg", "trans_deg"):
        row[k] = entry[k]["median"]
    for k in ("epe", "l1_inv", "sc_inv", "l1_rel"):
        row[k] = entry[k]["mean"]
    return row


def _resolved_json(cfg: TrainConfig) -> str:
    return json.dumps(config_to_dict(cfg), indent=2, sort_keys=True)


def _panel(out: dict[str, Any], prep: dict[str, Any]) -> Any:
    flow = out["flows"][-1][0, 0].detach().float()
    H, W = prep["source"].shape[-2:]
    flow = torch.nn.functional.interpolate(flow[None], size=(H, W), mode="bilinear", align_corners=False)[0]
    flow = flow * torch.tensor([W / out["flows"][-1].shape[-1], H / out["flows"][-1].shape[-2]],
                               device=flow.device).view(2, 1, 1)
    depth = out["depth"][0, 0] if "depth" in out else None
    gt = prep["depth"][0, 0] if bool(prep["has_depth"][0]) else None
    fgt = prep["flow"][0, 0] if bool(prep["has_flow"][0]) else None
    return training_panel(prep["source"][0], flow, depth, gt, fgt)


def train(cfg: TrainConfig, out_dir: str | Path, resume: bool = False, device: str | torch.device | None = None,
          quiet: bool = False, command: str = "", overwrite: bool = False) -> TrainResult:
    """Runs (or resumes) the stages of ``cfg``; the process group comes from the torchrun environment, if any.

    Args:
        cfg: the validated config.
        out_dir: run folder (created).
        resume: continue from ``OUT/checkpoints/last.pt`` (``last.prev.pt``, with a warning, when ``last.pt`` is
            unreadable); refused when ``OUT`` holds no checkpoint.
        device: ``cpu`` / ``cuda`` / ``cuda:K`` / None (CUDA if available).
        quiet: no progress bar.
        command: the command line, stored in checkpoints and the export record.
        overwrite: start a new run although ``OUT`` holds checkpoints of an earlier one (``last.pt``, or only
            ``best.pt`` / another ``.pt`` in ``OUT/checkpoints``): they are replaced as the new run saves.

    Returns:
        :class:`TrainResult`.

    Raises:
        ConfigError / FileNotFoundError: bad config or data (before any step).
        RuntimeError: ``OUT`` already holds a run or any checkpoint (a ``best.pt`` alone too) and neither
            ``resume`` nor ``overwrite`` is given, ``resume`` is True and ``OUT`` holds no checkpoint to continue
            from, ``resume`` and ``overwrite`` together, or the loss stayed non-finite.
        ValueError: ``resume`` and no readable checkpoint (``last.pt`` and ``last.prev.pt`` both corrupt).
    """
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    info = init_distributed(device)
    try:
        return _train(cfg, Path(out_dir), resume, info, quiet, command, overwrite)
    finally:
        cleanup_distributed()


def _train(cfg: TrainConfig, out: Path, resume: bool, info: DistInfo, quiet: bool, command: str,
           overwrite: bool = False) -> TrainResult:
    dev = info.device
    ckpt_path = out / "checkpoints" / "last.pt"
    existing = latest_checkpoint(out)
    if resume and overwrite:
        raise RuntimeError("--resume and --overwrite exclude each other (continue the run, or start a new one)")
    if existing is not None and not resume and not overwrite:
        raise RuntimeError(f"{out} already holds a training run ({existing}); pass --resume to continue it, "
                           "--overwrite to start a new run replacing it, or choose another --out")
    kept = sorted(p.name for p in (out / "checkpoints").glob("*.pt")) if (out / "checkpoints").is_dir() else []
    if existing is None and kept and not overwrite:  # e.g. only best.pt left: a new run would overwrite it
        raise RuntimeError(f"{out} holds checkpoint(s) {', '.join(kept)} but no last.pt to resume from; a new run "
                           "would overwrite them: pass --overwrite to start one there anyway, or choose another "
                           "--out")
    if existing is None and resume:
        raise RuntimeError(f"--resume: {out} holds no training checkpoint ({out / 'checkpoints' / 'last.pt'}) to "
                           "continue from; leave out --resume to start a new run there")
    train_sets, val_sets = check_data(cfg, info.world)
    extra_sets = extra_val_sets(cfg, sorted(val_sets)) if info.is_main else {}
    extra_logs: dict[str, CsvLog] = {}

    torch.manual_seed(cfg.seed)
    model = model_from_config(cfg).to(dev)
    state: dict[str, Any] = {"step": 0, "stage_index": 0, "stage_step": 0, "position": 0, "best": {},
                             "last_val": {}, "cpu_seconds": 0.0}
    ckpt = None
    commands = [command]
    if resume and existing is not None:
        existing, ckpt = load_latest_checkpoint(out, map_location="cpu")
        saved = config_from_dict(ckpt["config"])
        if saved.model != cfg.model:
            raise ConfigError(f"--resume: the run in {out} was trained with model {saved.model}, the config asks "
                              f"for {cfg.model}")
        model.load_state_dict(ckpt["model"], strict=True)
        for k in state:
            state[k] = ckpt.get(k, state[k])
        commands = list(ckpt.get("commands") or [ckpt.get("command", "")]) + [command]
        restore_rng_state(ckpt["rng"])
        log.info("resuming %s at step %d (stage %d, data position %d)", out, state["step"], state["stage_index"],
                 state["position"])

    resumed = ckpt is not None
    logger = TrainLogger(out, tensorboard=cfg.log.tensorboard, enabled=info.is_main, fresh=ckpt is None)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "resolved.json").write_text(_resolved_json(cfg))
        if ckpt is not None:
            logger.truncate_after(state["step"])
    total = cfg.total_steps
    bar = tqdm(total=total, initial=state["step"], desc="train", disable=quiet or not info.is_main,
               dynamic_ncols=True)
    scaler = torch.amp.GradScaler("cuda", enabled=resolve_amp(cfg.optim.amp, dev) == "fp16")
    _check_amp(cfg, dev)
    bare: FMD = model

    def save_last(opt: torch.optim.Optimizer, sched: Any, done: bool = False) -> None:
        if not info.is_main:
            return
        save_training_checkpoint({
            "kind": "fmd-train", "version": CHECKPOINT_VERSION,
            "model": strip_module_prefix({k: v.detach().cpu() for k, v in bare.state_dict().items()}),
            "model_config": bare.config.to_dict(),
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "scaler": scaler.state_dict(),
            "rng": capture_rng_state(), "config": config_to_dict(cfg), "command": commands[0],
            "commands": commands, "done": done,
            **{k: state[k] for k in ("step", "stage_index", "stage_step", "position", "best", "last_val",
                                     "cpu_seconds")},
        }, ckpt_path)

    def validate_and_keep_best(stage_i: int, stage: StageConfig) -> None:
        v = stage.max_views
        if v not in val_sets:
            return
        if info.is_main:
            row = _validate(bare, val_sets[v], dev)
            row.update(step=state["step"], stage=stage.name, cpu_minutes=float(state["cpu_seconds"]) / 60.0)
            logger.log_val(row)
            logger.flush()
            state["last_val"] = {k: row[k] for k in row}
            metric = _default_metric(stage)
            value = row.get(metric)
            best = state["best"]
            if value is not None and math.isfinite(value) and (best.get("stage_index") != stage_i or
                                                               value < best["value"]):
                state["best"] = {"stage_index": stage_i, "stage": stage.name, "metric": metric, "value": value,
                                 "step": state["step"]}
                bare.save(out / "checkpoints" / "best.pt",
                          extra={"step": state["step"], "stage": stage.name, "metric": metric, "value": value,
                                 "val": {k: x for k, x in row.items() if x is not None}, "command": command})
            log.info("step %d val: %s", state["step"], ", ".join(f"{k}={x:.4g}" for k, x in row.items()
                                                                 if isinstance(x, float)))
            for (name, views), ds in extra_sets.items():
                if views != v:
                    continue
                xrow = _validate(bare, ds, dev)
                xrow.update(step=state["step"], stage=stage.name, cpu_minutes=float(state["cpu_seconds"]) / 60.0)
                if name not in extra_logs:
                    extra_logs[name] = CsvLog(out / f"val_{name}.csv", VAL_COLUMNS, fresh=not resumed)
                    if resumed:
                        extra_logs[name].truncate_after(state["step"])
                extra_logs[name].write(xrow)
                logger._scalars(f"val_{name}", xrow, int(state["step"]))
                log.info("step %d val %s: %s", state["step"], name,
                         ", ".join(f"{k}={x:.4g}" for k, x in xrow.items() if isinstance(x, float)))
        if info.distributed:
            torch.distributed.barrier()

    bad_steps = 0
    cpu_start, cpu_before = time.process_time(), float(state["cpu_seconds"])
    budget_s = cfg.budget_minutes * 60.0
    out_of_budget = False
    for stage_i in range(state["stage_index"], len(cfg.stages)):
        if out_of_budget:
            break
        stage = cfg.stages[stage_i]
        if stage_i != state["stage_index"]:
            state.update(stage_index=stage_i, stage_step=0)
        if state["stage_step"] >= stage.steps:
            continue
        params = _set_stage_trainable(bare, stage.name)
        opt = torch.optim.Adam(params, lr=cfg.stage_lr(stage), betas=tuple(cfg.optim.betas),
                               weight_decay=cfg.optim.weight_decay)
        sched = scheduler_from_stage(opt, stage)
        if ckpt is not None and ckpt["stage_index"] == stage_i and ckpt["stage_step"] > 0:
            opt.load_state_dict(ckpt["optimizer"])
            sched.load_state_dict(ckpt["scheduler"])
            scaler.load_state_dict(ckpt["scaler"])
        ckpt = None
        net: nn.Module = bare
        if info.distributed:
            net = nn.parallel.DistributedDataParallel(bare, device_ids=[dev.index] if dev.type == "cuda" else None,
                                                      find_unused_parameters=True)
        batch_size = cfg.stage_batch_size(stage)
        dataset = train_sets[stage.max_views]
        sampler: Any
        if len(getattr(dataset, "sizes", ())) > 1:  # items of several sizes: one size per batch
            sampler = SizeGroupedBatches(dataset.size_of, len(dataset), batch_size, seed=cfg.seed,
                                         start=state["position"] // batch_size, rank=info.rank, world=info.world)
        else:
            sampler = StreamSampler(len(dataset), seed=cfg.seed, start=state["position"], rank=info.rank,
                                    world=info.world)
        loader = iter(make_loader(dataset, batch_size, sampler, cfg.data.num_workers,
                                  seed=cfg.seed * 1_000_003 + state["position"]))
        log.info("stage %d/%d '%s': %d steps, lr %.3g, batch %d, %d-%d views", stage_i + 1, len(cfg.stages),
                 stage.name, stage.steps, cfg.stage_lr(stage), batch_size, stage.min_views, stage.max_views)
        fwd_stage = _forward_stage(stage.name)
        stage_optim = stage_optim_section(cfg.optim, stage)
        window: dict[str, list[float]] = {}
        t_window = time.perf_counter()
        while state["stage_step"] < stage.steps:
            batch = next(loader)
            g = step_generator(cfg.seed, state["step"], info.rank)
            prep = prepare_batch(batch, stage, stage_optim, cfg.augment, g, device=dev)
            opt.zero_grad(set_to_none=True)
            with _autocast(cfg, dev):
                output = net(prep["source"], prep["targets"], prep["K"], T_tgt_src=prep["T_in"],
                             pose_known=prep["pose_known"], view_mask=prep["view_mask"], stage=fwd_stage)
            output = {k: (v.float() if isinstance(v, torch.Tensor) else
                          [x.float() for x in v] if isinstance(v, list) else v) for k, v in output.items()}
            loss, terms = stage_loss(output, prep, stage.name, cfg.optim)
            finite = torch.isfinite(loss.detach())
            if info.distributed:
                finite_t = finite.float().to(dev)
                torch.distributed.all_reduce(finite_t, op=torch.distributed.ReduceOp.MIN)
                finite = finite_t > 0
            if bool(finite):
                scaler.scale(loss).backward()
                if cfg.optim.grad_clip > 0:
                    scaler.unscale_(opt)
                    torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
                scaler.step(opt)
                scaler.update()
                bad_steps = 0
            else:
                bad_steps += 1
                log.warning("step %d: non-finite loss, step skipped (%s)", state["step"], terms)
                if bad_steps >= _MAX_BAD_STEPS:
                    raise RuntimeError(f"the loss was non-finite for {bad_steps} steps in a row at step "
                                       f"{state['step']}; lower the learning rate (stages.{stage_i}.lr)")
            lr_used = opt.param_groups[0]["lr"]
            sched.step()
            state["step"] += 1
            state["stage_step"] += 1
            state["position"] += batch_size * info.world
            bar.update(1)
            if bool(finite):
                for k, v in {"loss": float(loss.detach()), **terms, **step_metrics(output, prep)}.items():
                    window.setdefault(k, []).append(v)
            step = state["step"]
            if info.is_main and (step % cfg.log.every == 0 or state["stage_step"] == stage.steps):
                now = time.perf_counter()
                n_steps = max(len(window.get("loss", [])), 1)
                row = {k: sum(v) / len(v) for k, v in window.items() if v}
                row.update(step=step, stage=stage.name, lr=lr_used,
                           seconds_per_step=(now - t_window) / n_steps,
                           cpu_minutes=(cpu_before + time.process_time() - cpu_start) / 60.0)
                logger.log_train(row)
                bar.set_postfix(stage=stage.name, loss=f"{row.get('loss', float('nan')):.3f}")
                window, t_window = {}, now
            if info.is_main and cfg.log.image_every and step % cfg.log.image_every == 0:
                write_png(out / "images" / f"step_{step:07d}.png", _panel(output, prep))
            state["cpu_seconds"] = cpu_before + time.process_time() - cpu_start
            out_of_budget = budget_s > 0 and state["cpu_seconds"] >= budget_s
            stage_end = state["stage_step"] == stage.steps or out_of_budget
            if out_of_budget:
                log.info("budget of %.3g CPU-minutes spent at step %d (stage '%s', step %d of %d): validating, "
                         "saving and stopping", cfg.budget_minutes, step, stage.name, state["stage_step"],
                         stage.steps)
            if (cfg.val.every and step % cfg.val.every == 0) or stage_end:
                validate_and_keep_best(stage_i, stage)
                _set_stage_trainable(bare, stage.name)
            if (cfg.log.checkpoint_every and step % cfg.log.checkpoint_every == 0) or stage_end:
                save_last(opt, sched, done=stage_end and stage_i == len(cfg.stages) - 1 and not out_of_budget)
                logger.flush()
            if info.is_main and cfg.log.keep_every and step % cfg.log.keep_every == 0:
                bare.save(out / "checkpoints" / f"step_{step:07d}.pt", half=True,
                          extra={"step": step, "stage": stage.name, "command": command})
            if out_of_budget:
                break
        del loader
    bar.close()
    logger.close()
    result = TrainResult(model=bare, step=state["step"], last_val=state["last_val"], best=state["best"],
                         out_dir=out)
    if cfg.export_to and info.is_main:
        result.exported = export_run(out, cfg.export_to, command="(automatic: export_to of the training config)")
    return result
