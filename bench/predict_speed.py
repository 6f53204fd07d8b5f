"""Benchmark: ``FMD.predict`` of the shipped network, variants side by side (code trees and pose settings).

Each *variant* is a code tree and optional ``FlowMotionConfig`` overrides of the shipped network's parameter-free
settings (``fmnet.checkpoint.PARAMETER_FREE_FIELDS``), and runs in worker processes of its own (the tree first on
``PYTHONPATH``; ``--processes P`` of them, default 1). The workers take turns, one predict at a time, in a rotated
order every round, so a change of load on a shared machine hits every variant alike. On a VM one worker process can
also run up to 20% slower than another of the same code for its whole life (measured on 2026-12-25: three
processes of one tree at 246-315 ms), so compare over several (``--processes 4``); the table gives the median over
the rounds of all of a variant's processes of:

- ``wall ms``: wall-clock time of one ``FMD.predict`` (one source and ``--targets`` targets, in the variant's
  precision);
- ``cpu ms``: the worker's own CPU time for it (all its threads; with 2 threads on busy cores this includes
  the spinning of a thread waiting for a pre-empted one, so read it beside ``wall``);
- ``/ ref``: the ratio of each median to the first variant's (the reference);
- agreement with the reference on the same inputs: the largest rotation and translation difference over the
  targets (degrees) and the median over pixels of ``|log(depth / depth_ref)|``.

The inputs are a generated held-out scene (``--format synthetic --option preset=heldout``, seed 2000), made once
by this process and read by every worker, at ``--size``.

Variants: ``CODE[:FIELD=VALUE[,FIELD=VALUE...]]`` with CODE ``new`` (this tree) or the path of another tree (a
``git worktree`` of the commit before), FIELD a ``FlowMotionConfig`` field (TOML-typed value, e.g.
``new:pose_eval_refine="finest"``), or ``precision`` for ``FMD.default_precision`` (``new:precision="fp32"``; a
tree's own default otherwise: ``"auto"`` since 2026-12-25, ``"fp32"`` before), or ``pose_refine`` for
``FMD.default_pose_refine`` (``new:pose_refine="none"``).

``--breakdown`` instead prints where one predict's CPU time goes in this tree (forward hooks on the networks'
modules, wrappers around fmgeo's geometry), the profile this page's figures come from.

Usage:
    python bench/predict_speed.py --breakdown --threads 1 --rounds 5
    git worktree add --detach /tmp/fmd_base <commit before>
    python bench/predict_speed.py --threads 2 --rounds 9 \\
        --variants /tmp/fmd_base 'new' 'new:pose_eval_refine="finest"'
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _parse_variant(spec: str) -> tuple[str, dict]:
    code, _, rest = spec.partition(":")
    over = {}
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"variant {spec!r}: override {item!r} is not FIELD=VALUE")
        over[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
    tree = ROOT if code == "new" else Path(code).resolve()
    if not (tree / "fmnet" / "__init__.py").is_file():
        raise SystemExit(f"variant {spec!r}: {tree} is not an fmd code tree (no fmnet/__init__.py)")
    return str(tree), over


# ----------------------------------------------------------------------------------------------------------------
# worker: one variant, commands on stdin ("run N", "save N PATH", "quit"), one JSON line out per command

def _worker(args: argparse.Namespace) -> int:
    import dataclasses
    import time

    import torch

    torch.set_num_threads(args.threads)
    import fmnet

    model = fmnet.load()
    over = json.loads(args.overrides)
    if "precision" in over:  # predict's precision, not a FlowMotionConfig field
        model.default_precision = over.pop("precision")
    if "pose_refine" in over:  # predict's pose_refine (a tree's own default otherwise)
        model.default_pose_refine = over.pop("pose_refine")
    if over:
        config = model.config.replace(flow=dataclasses.replace(model.config.flow, **over))
        tuned = fmnet.FMD(config)
        tuned.load_state_dict(model.state_dict())
        model = tuned.eval()
    inputs = torch.load(args.inputs, weights_only=True)

    def predict(n: int):
        return model.predict(inputs["source"], inputs["targets"][:, :n], inputs["K"])

    for n in args.targets:  # warm-up
        predict(n)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if cmd[0] == "quit":
            break
        n = int(cmd[1])
        if cmd[0] == "run":
            c0, w0 = time.process_time(), time.perf_counter()
            predict(n)
            print(json.dumps({"wall": time.perf_counter() - w0, "cpu": time.process_time() - c0}), flush=True)
        elif cmd[0] == "save":
            r = predict(n)
            torch.save({"R": r.R, "t": r.t, "depth": r.depth}, cmd[2])
            print(json.dumps({"saved": cmd[2]}), flush=True)
    return 0


# ----------------------------------------------------------------------------------------------------------------

def _make_inputs(path: str, size: tuple[int, int], targets: int) -> None:
    import torch

    from fmnet.data import make_dataset

    ds = make_dataset("synthetic", num_views=1 + targets, size=size, preset="heldout", seed=2000)
    s = ds[0]
    torch.save({"source": s["source"][None], "targets": s["targets"][None], "K": s["K"][None]}, path)


def _breakdown(args: argparse.Namespace, inputs_path: str) -> None:
    """Process CPU time of the parts of one predict (this tree, the shipped network, fp32), by wrapping them:
    the networks' modules by forward hooks, fmgeo's geometry and ``FMD.predict``'s own triangulation by wrappers.
    Nested parts are included in their parents (the ``pose heads`` row holds the confidence convs and the solve).
    Run it with ``--threads 1``: with more threads the CPU time counts the threads' waiting."""
    import collections
    import time

    import torch

    import fmgeo
    import fmnet
    import fmnet.depth
    import fmnet.model

    torch.set_num_threads(args.threads)
    model = fmnet.load()
    inputs = torch.load(inputs_path, weights_only=True)
    acc: dict[str, float] = collections.defaultdict(float)

    def wrap(module, name: str, label: str) -> None:
        fn = getattr(module, name)

        def timed(*a, **k):
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                acc[label] += time.process_time() - c0
        setattr(module, name, timed)

    def hook(module: torch.nn.Module, label: str) -> None:
        start: list[float] = []
        module.register_forward_pre_hook(lambda *a: start.append(time.process_time()))
        module.register_forward_hook(lambda *a: acc.__setitem__(label, acc[label] + time.process_time() - start.pop()))

    parts = {"cost volumes (window, fmgeo)": ("window_cost_volume",),
             "cost volumes (epipolar, fmgeo; F and flow projection included)":
                 ("epipolar_cost_volume", "regularize_flow", "fundamental_from_pose"),
             "pose solve (fmgeo.pose_from_flow: 8-point, IRLS, cheirality, Sampson steps)": ("pose_from_flow",)}
    for label, names in parts.items():
        for n in names:
            wrap(fmgeo, n, label)
    for n in ("_triangulate_targets", "parallax_validity", "triangulation_scale"):
        wrap(fmnet.model, n, "predict: validity and depth scale (triangulation)")
    wrap(fmnet.model, "_refine_with_tracks", "predict: pose_refine=\"tracks\" (corners, Lucas-Kanade, pose solve)")
    wrap(fmnet.depth, "triangulation_anchor_inputs", "depth: triangulation anchor")
    fm, dn = model.flow_motion, model.depth_net
    hook(fm.pyramid, "feature pyramids")
    for est in fm.estimators.values():
        hook(est, "flow estimators")
    for head in fm.pose_heads.values():
        hook(head, "pose heads (confidence convs + solve)")
        hook(head.hidden, "pose: confidence convs")
        hook(head.logit, "pose: confidence convs")
    hook(dn, "depth network (all)")
    hook(dn.encoder, "depth: encoder")
    hook(dn.decoder, "depth: fusion decoder")
    n = max(args.targets)
    with torch.no_grad():
        for _ in range(2):
            model.predict(inputs["source"], inputs["targets"][:, :n], inputs["K"])
        acc.clear()
        total = 0.0
        for _ in range(args.rounds):
            c0 = time.process_time()
            model.predict(inputs["source"], inputs["targets"][:, :n], inputs["K"])
            total += time.process_time() - c0
    print(f"CPU time of the parts of predict ({n} target(s), {args.threads} thread(s), mean of {args.rounds})")
    print("| part | ms | share |")
    print("|---|---:|---:|")
    for label, v in sorted(acc.items(), key=lambda kv: -kv[1]):
        print(f"| {label} | {1e3 * v / args.rounds:.1f} | {v / total:.0%} |")
    print(f"| predict (all) | {1e3 * total / args.rounds:.1f} | 100% |")


def _agreement(ref: dict, other: dict) -> tuple[float, float, float]:
    import torch

    import fmgeo

    R0, R1 = ref["R"].flatten(0, 1).double(), other["R"].flatten(0, 1).double()
    t0, t1 = ref["t"].flatten(0, 1).double(), other["t"].flatten(0, 1).double()
    dR = fmgeo.rotation_error_deg(R1, R0).max().item()
    dt = fmgeo.translation_error_deg(t1, t0).max().item()
    d0, d1 = ref["depth"].double(), other["depth"].double()
    ok = (d0 > 0) & (d1 > 0) & torch.isfinite(d0) & torch.isfinite(d1)
    dd = (d1[ok].log() - d0[ok].log()).abs().median().item()
    return dR, dt, dd


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="+", default=["new"], help="CODE[:FIELD=VALUE,...] (first = reference)")
    p.add_argument("--threads", type=int, default=2, help="torch threads per worker (default 2)")
    p.add_argument("--rounds", type=int, default=7, help="interleaved rounds (default 7)")
    p.add_argument("--processes", type=int, default=1,
                   help="worker processes per variant (default 1); on a VM one process can run 20%% slower than "
                        "another of the same code for its whole life, so compare over several")
    p.add_argument("--size", default="320x256", help="WxH (default 320x256)")
    p.add_argument("--targets", type=int, nargs="+", default=[1], help="numbers of targets to time (default 1)")
    p.add_argument("--breakdown", action="store_true",
                   help="instead: CPU time of the parts of predict in this tree (use --threads 1)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--overrides", default="{}", help=argparse.SUPPRESS)
    p.add_argument("--inputs", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return _worker(args)
    if args.rounds < 1 or args.threads < 1 or args.processes < 1 or min(args.targets) < 1:
        raise SystemExit("--rounds, --threads, --processes and --targets must be >= 1")
    w, h = (int(v) for v in args.size.lower().split("x"))
    if args.breakdown:
        with tempfile.TemporaryDirectory() as tmp:
            _make_inputs(os.path.join(tmp, "inputs.pt"), (w, h), max(args.targets))
            _breakdown(args, os.path.join(tmp, "inputs.pt"))
        return 0
    variants = [(spec, *_parse_variant(spec)) for spec in args.variants]
    with tempfile.TemporaryDirectory() as tmp:
        inputs = os.path.join(tmp, "inputs.pt")
        _make_inputs(inputs, (w, h), max(args.targets))
        workers = []  # args.processes per variant: worker k belongs to variant k // args.processes
        for spec, tree, over in variants:
            env = dict(os.environ, PYTHONPATH=os.pathsep.join([tree, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
            cmd = [sys.executable, str(HERE / "predict_speed.py"), "--worker", "--threads", str(args.threads),
                   "--overrides", json.dumps(over), "--inputs", inputs, "--targets", *map(str, args.targets)]
            for _ in range(args.processes):
                workers.append(subprocess.Popen(cmd, env=env, cwd=tmp, stdin=subprocess.PIPE,
                                                stdout=subprocess.PIPE, text=True))

        def ask(k: int, line: str) -> dict:
            workers[k].stdin.write(line + "\n")
            workers[k].stdin.flush()
            out = workers[k].stdout.readline()
            if not out:
                raise SystemExit(f"worker of variant {variants[k // args.processes][0]!r} ended (see its error above)")
            return json.loads(out)

        for k, wk in enumerate(workers):
            if not json.loads(wk.stdout.readline() or "{}").get("ready"):
                raise SystemExit(f"worker of variant {variants[k // args.processes][0]!r} did not start "
                                 "(see its error above)")
        times = {(k, n): [] for k in range(len(workers)) for n in args.targets}
        for r in range(args.rounds):
            order = list(range(len(workers)))
            order = order[r % len(order):] + order[:r % len(order)]
            for n in args.targets:
                for k in order:
                    times[k, n].append(ask(k, f"run {n}"))
        import torch

        outs = {}
        for i in range(len(variants)):
            for n in args.targets:
                path = os.path.join(tmp, f"out_{i}_{n}.pt")
                ask(i * args.processes, f"save {n} {path}")
                outs[i, n] = torch.load(path, weights_only=True)
        for wk in workers:
            wk.stdin.write("quit\n")
            wk.stdin.close()
            wk.wait()
    P = args.processes
    print(f"predict {w}x{h}, {args.threads} thread(s), median of {args.rounds} interleaved rounds"
          + (f" x {P} worker processes per variant (process medians: lowest-highest)" if P > 1 else ""))
    print("| variant | targets | wall ms | / ref | cpu ms | / ref | rot. diff deg | transl. diff deg | "
          "depth med abs log ratio |" + (" process wall ms |" if P > 1 else ""))
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|" + ("---:|" if P > 1 else ""))

    def of(i: int, n: int, key: str) -> list[float]:
        return [x[key] for k in range(i * P, (i + 1) * P) for x in times[k, n]]

    for n in args.targets:
        ref_w = statistics.median(of(0, n, "wall"))
        ref_c = statistics.median(of(0, n, "cpu"))
        for i, (spec, _, _) in enumerate(variants):
            wall = statistics.median(of(i, n, "wall"))
            cpu = statistics.median(of(i, n, "cpu"))
            dR, dt, dd = _agreement(outs[0, n], outs[i, n])
            per = sorted(statistics.median(x["wall"] for x in times[k, n]) for k in range(i * P, (i + 1) * P))
            spread = f" {1e3 * per[0]:.0f}-{1e3 * per[-1]:.0f} |" if P > 1 else ""
            print(f"| {spec} | {n} | {1e3 * wall:.0f} | {wall / ref_w:.2f} | {1e3 * cpu:.0f} | {cpu / ref_c:.2f} | "
                  f"{dR:.2g} | {dt:.2g} | {dd:.2g} |{spread}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
