"""The measuring and training part of bench/gpu_session.sh (one prepared GPU session, or a CPU rehearsal).

Steps, each writing under ``--out`` (``$OUT`` on the device machine):

1. ``predict`` at 320x256 (one source, one target, the shipped weights): median ms over ``--predict-reps`` after
   warm-ups, in fp32, bf16 autocast and fp16 autocast (the paper: 42 ms per pair on a GPU), with the median
   |log ratio| of the depth against fp32;
2. training throughput of the small preset (batch ``--batch``, ``--train-size``, all four losses) with
   ``amp = none / bf16 / fp16`` (fp16 with the GradScaler; CUDA only) -> s/step and samples/s;
3. ``fmd train`` from the shipped weights with ``optim.amp = --amp`` for the minutes left before ``--minutes``
   (the step count sized from step 2's samples/s, the run stopped with SIGINT if it overruns; the run is
   resumable), data generated on the fly by ``--workers`` DataLoader processes (the generator is CPU code), a
   validation on 12 held-out generated scenes every ``--val-every`` steps -> ``train.csv``, ``val.csv``,
   ``val.md`` (the validation table), ``fmd_gpu.pt`` (the best weights) and ``train.log``; the config is printed
   to the log. The timings go to ``timings.json`` and, as a table, to stdout.

Usage (see bench/gpu_session.sh):
    python bench/gpu_session.py --out OUT --minutes 9 --device cuda
    python bench/gpu_session.py --out /tmp/gs --minutes 1 --device cpu      # the rehearsal
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import logging
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

import fmgeo
import fmnet
from fmnet.precision import cpu_capabilities

from _profiling import random_training_batch  # bench/ is the script folder, first on sys.path

log = logging.getLogger("gpu_session")


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _amp(kind: str, dev: torch.device):
    if kind in ("none", "fp32"):
        return contextlib.nullcontext()
    return torch.autocast(dev.type, dtype=torch.bfloat16 if kind == "bf16" else torch.float16)


def _kinds(dev: torch.device) -> list[str]:
    """Precisions timed: fp16 on CUDA only; bf16 only where the device runs it natively (an emulated bf16 took
    41x the fp32 predict on an AVX2-only CPU, which would eat a rehearsal's budget)."""
    from fmnet.precision import bf16_native

    return ["fp32"] + (["bf16"] if bf16_native(dev)[0] else []) + (["fp16"] if dev.type == "cuda" else [])


def time_predict(dev: torch.device, reps: int) -> dict[str, float]:
    from fmnet.data import SyntheticDataset

    net = fmnet.load(device=dev)
    s = SyntheticDataset(1, num_views=2, size=(320, 256), seed=1000)[0]
    x, y, K = s["source"][None].to(dev), s["targets"][None].to(dev), s["K"][None].float().to(dev)
    out = {}
    ref = None
    for kind in _kinds(dev):
        def run():
            with _amp(kind, dev):
                return net.predict(x, y, K)
        for _ in range(3 if dev.type == "cuda" else 1):
            run()
        _sync(dev)
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            r = run()
            _sync(dev)
            ts.append(time.perf_counter() - t0)
        out[f"predict_ms_{kind}"] = 1000 * statistics.median(ts)
        d = r.depth.float()
        if ref is None:
            ref = d
        ok = (d > 0) & (ref > 0)
        out[f"depth_logratio_{kind}"] = float((d[ok].log() - ref[ok].log()).abs().median())
    return out


def time_training(dev: torch.device, batch: int, size: tuple[int, int], steps: int) -> dict[str, float]:
    W, H = size
    out = {}
    for kind in [{"fp32": "none"}.get(k, k) for k in _kinds(dev)]:
        torch.manual_seed(0)
        model = fmnet.load(device=dev).train()  # the shipped network: its pose solver and depth anchor included
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        scaler = torch.amp.GradScaler("cuda", enabled=kind == "fp16")
        b = random_training_batch(batch, H, W, dev)
        K, src, tgt, gt_depth, gt_flow, zeros, ones = (b[k] for k in ("K", "src", "tgt", "gt_depth", "gt_flow",
                                                                      "zeros", "ones"))

        def step():
            with _amp(kind, dev):
                o = model(src, tgt, K)
            o = {k: (v.float() if isinstance(v, torch.Tensor) else [x.float() for x in v]) for k, v in o.items()}
            loss = (fmgeo.flow_loss(o["flows"], gt_flow)
                    + fmgeo.motion_loss(o["rotations"], o["translations"], zeros, ones)
                    + fmgeo.scale_invariant_depth_loss(o["log_depths"], gt_depth)
                    + fmgeo.depth_gradient_loss(o["log_depths"], gt_depth))
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()

        for _ in range(2):
            step()
        _sync(dev)
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        _sync(dev)
        dt = (time.perf_counter() - t0) / steps
        out[f"train_s_per_step_{kind}"] = dt
        out[f"train_samples_per_s_{kind}"] = batch / dt
        del model, opt
    return out


_CONFIG = """# written by bench/gpu_session.py: fine-tune of the shipped weights for the minutes of one GPU session
seed = 3
threads = {threads}

[model]
preset = "small"
init = "{init}"
pose_solver = "{pose_solver}"
depth_anchor = "{depth_anchor}"
pose_refine_steps = {pose_refine_steps}

[data]
format = "synthetic"
size = "{size}"
num_workers = {workers}
# the data distribution of the shipped runs 7 and 8 (experiments/configs/cpu_small_wide_forward_run8.toml)
options = {{ length = 1000000, seed = 3, preset = "wide", generator = {{ fov_deg = [30, 100], scene_kinds = ["room", "street", "street"], motions = ["forward", "forward", "forward", "sideways", "orbit", "roll", "random", "pan"] }} }}

[val]
format = "synthetic"
samples = 12
every = {val_every}
options = {{ length = 12, seed = 2000, preset = "heldout" }}

[optim]
batch_size = {batch}
lr = 3e-4
grad_clip = 10.0
known_pose_prob = 0.8
motion_weight = 3.0
amp = "{amp}"

[log]
every = 10
image_every = 0
checkpoint_every = {ckpt_every}

[[stages]]
name = "flow"
steps = {flow_steps}
lr = 3e-4
warmup = {flow_warmup}
min_lr_ratio = 0.1
known_pose_prob = 0.5

[[stages]]
name = "depth"
steps = {depth_steps}
lr = 2e-4
warmup = {depth_warmup}
known_pose_prob = 0.5
"""


def train_for(args, dev: torch.device, seconds: float, samples_per_s: float) -> dict:
    out = Path(args.out)
    # the measured throughput with synthetic tensors is an upper bound: data, validation and checkpoints cost too
    steps = max(4, int(0.6 * seconds * samples_per_s / args.batch))
    flow_steps = max(2, int(0.7 * steps))
    depth_steps = max(2, steps - flow_steps)
    cfg_path = Path(args.run_dir + ".toml")  # printed into the log: at most 8 files come back from a device run
    init = Path(fmnet.__file__).resolve().parent / "weights" / "fmd_default.pt"
    from fmnet.checkpoint import read_checkpoint

    shipped = read_checkpoint(init)["config"]  # the model settings the shipped weights were trained with
    cfg_path.write_text(_CONFIG.format(
        threads=0 if dev.type == "cuda" else 1, init=init, pose_solver=shipped["flow"]["pose_solver"],
        depth_anchor=shipped["depth"]["anchor"], pose_refine_steps=shipped["flow"]["pose_refine_steps"], size=f"{args.train_size[0]}x{args.train_size[1]}",
        workers=args.workers, val_every=max(2, min(args.val_every, flow_steps)), batch=args.batch, amp=args.amp,
        ckpt_every=max(2, min(200, steps // 4)), flow_steps=flow_steps, depth_steps=depth_steps,
        flow_warmup=min(20, flow_steps // 4), depth_warmup=min(10, depth_steps // 4)))
    log.info("config %s:\n%s", cfg_path, cfg_path.read_text())
    run_dir = Path(args.run_dir)
    if run_dir.exists():
        shutil.rmtree(run_dir)
    cmd = [sys.executable, "-m", "fmnet", "train", "--config", str(cfg_path), "--out", str(run_dir), "--device",
           str(dev), "--quiet"]
    log.info("training %d steps (%d flow + %d depth) for at most %.0f s: %s", steps, flow_steps, depth_steps,
             seconds, " ".join(cmd))
    t0 = time.perf_counter()
    with open(out / "train.log", "w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
        try:
            rc = proc.wait(timeout=seconds)
        except subprocess.TimeoutExpired:
            log.warning("training overran its %.0f s: SIGINT (the run keeps its last checkpoint)", seconds)
            proc.send_signal(signal.SIGINT)
            try:
                rc = proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
    elapsed = time.perf_counter() - t0
    res = {"train_rc": rc, "train_seconds": elapsed, "train_steps_planned": steps}
    for name in ("train.csv", "val.csv"):
        if (run_dir / name).is_file():
            shutil.copy(run_dir / name, out / name)
    best = run_dir / "checkpoints" / "best.pt"
    if best.is_file():
        shutil.copy(best, out / "fmd_gpu.pt")
    if (out / "val.csv").is_file():
        rows = list(csv.DictReader(open(out / "val.csv")))
        keys = [k for k in ("step", "stage", "rot_deg", "trans_deg", "epe", "l1_inv", "sc_inv", "l1_rel") if rows
                and k in rows[0]]
        lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
        lines += ["| " + " | ".join(str(r[k])[:8] for k in keys) + " |" for r in rows]
        (out / "val.md").write_text("\n".join(lines) + "\n")
        res["val_rows"] = len(rows)
    if (out / "train.csv").is_file():
        rows = list(csv.DictReader(open(out / "train.csv")))
        sps = [float(r["seconds_per_step"]) for r in rows if r.get("seconds_per_step")]
        if sps:
            res["train_csv_seconds_per_step_median"] = statistics.median(sps)
            res["train_csv_steps"] = int(rows[-1]["step"])
    return res


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--minutes", type=float, default=9.0, help="the whole session's budget, counted from --t0")
    ap.add_argument("--t0", type=float, default=None, help="epoch seconds the session started (default now)")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--predict-reps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--train-size", type=_size, default=(256, 192))
    ap.add_argument("--timing-steps", type=int, default=10)
    ap.add_argument("--amp", default="auto", choices=("none", "auto", "bf16", "fp16"),
                    help="optim.amp of the training run (default auto: bf16 where native, else none)")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 2))
    ap.add_argument("--val-every", type=int, default=200)
    ap.add_argument("--run-dir", default="/tmp/fmd_gpu_run")
    ap.add_argument("--reserve", type=float, default=45.0, help="seconds kept for copying results (default 45)")
    ap.add_argument("--min-train", type=float, default=0.0,
                    help="train at least this many seconds even past the budget (the CPU rehearsal: 60)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    t0 = args.t0 or time.time()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dev = torch.device(args.device)
    if dev.type == "cpu":
        torch.set_num_threads(1)  # a rehearsal on a shared CPU: more threads spin and run slower
    info = {"torch": torch.__version__, "device": str(dev), "cpu": cpu_capabilities(), "cores": os.cpu_count()}
    if dev.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(dev)
        torch.backends.cudnn.benchmark = True
    log.info("%s", info)
    res: dict = {"info": info}
    res.update(time_predict(dev, args.predict_reps))
    log.info("predict: %s", {k: round(v, 3) for k, v in res.items() if k.startswith(("predict", "depth"))})
    res.update(time_training(dev, args.batch, args.train_size, args.timing_steps))
    log.info("training: %s", {k: round(v, 3) for k, v in res.items() if k.startswith("train")})
    (out / "timings.json").write_text(json.dumps(res, indent=2))
    left = args.minutes * 60 - (time.time() - t0) - args.reserve
    from fmnet.train import resolve_amp

    args.amp = resolve_amp(args.amp, dev)
    key = f"train_samples_per_s_{args.amp}"
    if max(left, args.min_train) > 20:
        res.update(train_for(args, dev, max(left, args.min_train), res.get(key, res["train_samples_per_s_none"])))
    else:
        log.warning("only %.0f s left: no training run", left)
    (out / "timings.json").write_text(json.dumps(res, indent=2))
    lines = [f"# GPU session: {info.get('gpu', 'CPU rehearsal')}, torch {torch.__version__}", "",
             "| what | value |", "|---|---:|"]
    lines += [f"| {k} | {v:.4g} |" for k, v in res.items() if isinstance(v, (int, float))]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
