"""Benchmark: fp32 against bf16 (autocast), and this code against an older commit, side by side in one run.

Prints the CPU's low-precision capabilities (``fmnet.precision.cpu_capabilities``), then for each *variant*
(a code tree and a precision) the median over interleaved rounds of:

- ``step s``: one training step of the small preset (batch 4, 192x160, one target, all four losses: forward
  under autocast, losses in float32, backward) and ``samples/s`` = batch / step time;
- ``predict ms`` at 320x256 and 640x480 (one source, one target, the shipped weights, ``FMD.predict``);
- ``peak MiB``: peak of live torch allocations during one 320x256 predict (the profiler's ``[memory]`` records,
  as bench/network.py);
- ``depth |log r|``: median over pixels of ``|log(depth / depth_ref)|`` of the 320x256 and 640x480 predicts on a
  generated scene (seed 1000), against the first variant (the reference, normally fp32 of the old code).

Each variant runs in its own worker process (``python bench/precision.py --worker ...`` with the variant's code
tree first on ``PYTHONPATH``); the variants take turns round after round, so a load change on a shared machine
hits all of them alike, and ratios are taken between medians. ``--clock cpu`` (with ``--threads 1``) measures
each worker's own CPU time, immune to other processes waiting for the cores; ``wall`` is the wall clock.

Variants: ``CODE:PRECISION[:fastnorm]`` with CODE ``new`` (this tree) or a path (e.g. a ``git worktree`` of the
commit before, see docs/performance.md), PRECISION ``fp32`` or ``bf16``; ``fastnorm`` replaces the
``F.normalize`` of the cost-volume features in fmnet/flow_motion.py by ``fmgeo.normalize_features`` for the run
(a measurement of that change, not applied to the code).

Usage:
    git worktree add --detach /tmp/fmd_base <commit>
    python bench/precision.py --threads 1 --clock cpu --rounds 3 \\
        --variants /tmp/fmd_base:fp32 new:fp32 new:bf16 new:fp32:fastnorm new:bf16:fastnorm
    python bench/precision.py --device cuda --variants new:fp32 new:bf16        # on a GPU
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


# ----------------------------------------------------------------------------------------------------------------
# worker: one variant, one round

def _worker(args: argparse.Namespace) -> int:
    import contextlib
    import types

    import numpy as np
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    import fmgeo
    import fmnet
    from fmnet.config import PRESETS
    from fmnet.model import FMD

    from _profiling import cpu_peak_bytes, random_training_batch  # bench/ (the script's folder) is sys.path[0]

    dev = torch.device(args.device)
    clock = time.process_time if args.clock == "cpu" else time.perf_counter

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    if args.fastnorm:
        import fmnet.flow_motion as fm

        fm.nnf = types.SimpleNamespace(normalize=lambda f, dim=1, eps=1e-12: fmgeo.normalize_features(f, eps))

    def amp():
        if args.precision == "fp32":
            return contextlib.nullcontext()
        return torch.autocast(dev.type, dtype=torch.bfloat16)

    def timed(fn, reps):
        fn()
        sync()
        ts = []
        for _ in range(reps):
            t0 = clock()
            fn()
            sync()
            ts.append(clock() - t0)
        return ts

    out: dict = {"fmnet": str(Path(fmnet.__file__).parent), "threads": torch.get_num_threads()}
    # training step, small preset, batch 4, 192x160
    torch.manual_seed(0)
    B, H, W = 4, 160, 192
    model = FMD(PRESETS["small"]()).to(dev).train()
    b = random_training_batch(B, H, W, dev)
    K, src, tgt, gt_depth, gt_flow, zeros, ones = (b[k] for k in ("K", "src", "tgt", "gt_depth", "gt_flow", "zeros",
                                                                  "ones"))

    def step():
        with amp():
            o = model(src, tgt, K)
        o = {k: (v.float() if isinstance(v, torch.Tensor) else [x.float() for x in v]) for k, v in o.items()}
        loss = (fmgeo.flow_loss(o["flows"], gt_flow) + fmgeo.motion_loss(o["rotations"], o["translations"], zeros, ones)
                + fmgeo.scale_invariant_depth_loss(o["log_depths"], gt_depth)
                + fmgeo.depth_gradient_loss(o["log_depths"], gt_depth))
        model.zero_grad(set_to_none=True)
        loss.backward()

    if not args.skip_train:
        out["step_s"] = timed(step, args.reps)
    del model
    # predict with the shipped weights on a generated scene
    net = fmnet.load(device=dev)
    kw = {} if args.precision == "fp32" or not _has_precision(net) else {"precision": args.precision}
    for W_, H_ in ((320, 256), (640, 480)):
        s = torch.load(Path(args.scenes) / f"scene_{W_}x{H_}.pt", weights_only=True)  # rendered once by the driver
        x, y, Kp = s["source"][None].to(dev), s["targets"][None].to(dev), s["K"][None].float().to(dev)

        def pred():
            with amp() if not kw else contextlib.nullcontext():
                return net.predict(x, y, Kp, **kw)

        out[f"predict_{W_}x{H_}_s"] = timed(pred, args.reps)
        depth = pred().depth.float().cpu().numpy()
        np.save(Path(args.out) / f"depth_{W_}x{H_}.npy", depth)
        if (W_, H_) == (320, 256):
            if dev.type == "cuda":
                torch.cuda.reset_peak_memory_stats(dev)
                base = torch.cuda.memory_allocated(dev)
                pred()
                sync()
                out["peak_mib"] = (torch.cuda.max_memory_allocated(dev) - base) / 2**20
            else:
                with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU],
                                            profile_memory=True) as prof:
                    pred()
                out["peak_mib"] = cpu_peak_bytes(prof) / 2**20
    (Path(args.out) / "result.json").write_text(json.dumps(out))
    return 0


def _has_precision(net) -> bool:
    import inspect

    return "precision" in inspect.signature(net.predict).parameters


# ----------------------------------------------------------------------------------------------------------------
# driver

def _parse_variant(text: str) -> dict:
    parts = text.split(":")
    if len(parts) not in (2, 3) or parts[1] not in ("fp32", "bf16") or (len(parts) == 3 and parts[2] != "fastnorm"):
        raise SystemExit(f"--variants: expected CODE:fp32|bf16[:fastnorm], got {text!r}")
    code = ROOT if parts[0] == "new" else Path(parts[0]).resolve()
    if not (code / "fmnet").is_dir():
        raise SystemExit(f"--variants {text}: {code} holds no fmnet package")
    return {"name": text, "code": code, "precision": parts[1], "fastnorm": len(parts) == 3}


def _commit(code: Path) -> str:
    try:
        return subprocess.run(["git", "-C", str(code), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip() + (
            "+changes" if subprocess.run(["git", "-C", str(code), "status", "--porcelain", "--untracked-files=no"],
                                         capture_output=True, text=True).stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "?"


def _run_variant(v: dict, args: argparse.Namespace, tmp: Path) -> dict:
    out = tmp / f"{abs(hash((v['name'], time.time())))}"
    out.mkdir()
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--out", str(out), "--precision",
           v["precision"], "--device", args.device, "--scenes", str(tmp), "--clock", args.clock, "--reps", str(args.reps)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if v["fastnorm"]:
        cmd.append("--fastnorm")
    if args.skip_train:
        cmd.append("--skip-train")
    env = dict(os.environ, PYTHONPATH=f"{v['code']}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    subprocess.run(cmd, cwd=v["code"], env=env, check=True)
    res = json.loads((out / "result.json").read_text())
    res["dir"] = out
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--variants", nargs="+", default=["new:fp32", "new:bf16"])
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (default 2)")
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions per round after a warm-up (default 3)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--skip-train", action="store_true", help="predict rows only")
    ap.add_argument("--json", type=Path, default=None, help="also write the medians as JSON")
    # worker-only
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--precision", default="fp32", help=argparse.SUPPRESS)
    ap.add_argument("--fastnorm", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scenes", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return _worker(args)

    import numpy as np
    import torch

    from fmnet.precision import cpu_capabilities

    variants = [_parse_variant(t) for t in args.variants]
    caps = cpu_capabilities()
    print(f"# precision benchmark, torch {torch.__version__}, device {args.device}"
          + (f" ({torch.cuda.get_device_name(0)})" if args.device.startswith("cuda") else ""))
    print(f"# CPU: {caps['cpu']}; avx512f {caps['avx512f']}, avx512_bf16 {caps['avx512_bf16']}, amx_bf16 "
          f"{caps['amx_bf16']}, amx_fp16 {caps['amx_fp16']}, oneDNN bf16 {caps['mkldnn_bf16']}; "
          f"{os.cpu_count()} cores, threads {args.threads or 'torch default'}, {args.clock} clock")
    print(f"# load average at start {os.getloadavg()[0]:.2f}; {args.rounds} interleaved rounds x {args.reps} reps")
    for v in variants:
        print(f"#   {v['name']}: {v['code']} @ {_commit(v['code'])}")
    sys.stdout.flush()
    times: dict[str, dict[str, list]] = {v["name"]: {} for v in variants}
    last: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        from fmnet.data import SyntheticDataset

        for W_, H_ in ((320, 256), (640, 480)):
            s = SyntheticDataset(1, num_views=2, size=(W_, H_), seed=1000)[0]
            torch.save({k: s[k] for k in ("source", "targets", "K")}, Path(tmp) / f"scene_{W_}x{H_}.pt")
        for r in range(args.rounds):
            for v in variants:
                res = _run_variant(v, args, Path(tmp))
                for k, x in res.items():
                    if k.endswith("_s"):
                        times[v["name"]].setdefault(k, []).extend(x)
                    elif k == "peak_mib":
                        times[v["name"]].setdefault(k, []).append(x)
                last[v["name"]] = res
                print(f"# round {r + 1}: {v['name']} done ({res['fmnet']}, {res['threads']} threads)", flush=True)
        ref = variants[0]["name"]
        med = {n: {k: statistics.median(x) for k, x in d.items()} for n, d in times.items()}
        logr = {}
        for v in variants:
            logr[v["name"]] = {}
            for size in ("320x256", "640x480"):
                a = np.load(last[v["name"]]["dir"] / f"depth_{size}.npy")
                b = np.load(last[ref]["dir"] / f"depth_{size}.npy")
                ok = (a > 0) & (b > 0) & np.isfinite(a) & np.isfinite(b)
                logr[v["name"]][size] = float(np.median(np.abs(np.log(a[ok]) - np.log(b[ok]))))
    print()
    print(f"| variant | step s | samples/s | step / ref | predict 320x256 ms | / ref | predict 640x480 ms | / ref | "
          f"peak MiB 320x256 | depth median abs log ratio vs {ref} (320x256 / 640x480) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    r0 = med[ref]
    for v in variants:
        m = med[v["name"]]
        step = m.get("step_s")
        cells = [v["name"],
                 f"{step:.3f}" if step else "-", f"{4 / step:.2f}" if step else "-",
                 f"{step / r0['step_s']:.2f}" if step and r0.get("step_s") else "-",
                 f"{1000 * m['predict_320x256_s']:.0f}", f"{m['predict_320x256_s'] / r0['predict_320x256_s']:.2f}",
                 f"{1000 * m['predict_640x480_s']:.0f}", f"{m['predict_640x480_s'] / r0['predict_640x480_s']:.2f}",
                 f"{m['peak_mib']:.0f}",
                 f"{logr[v['name']]['320x256']:.4f} / {logr[v['name']]['640x480']:.4f}"]
        print("| " + " | ".join(cells) + " |")
    if args.json:
        args.json.write_text(json.dumps({"medians": med, "log_ratio": logr, "capabilities": caps,
                                         "variants": [v["name"] for v in variants]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
