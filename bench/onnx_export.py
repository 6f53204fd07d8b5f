"""ONNX export of the shipped weights: onnxruntime vs FMD.predict, agreement of both depth outputs and latency.

Exports at --size with --views targets and runs both on a rendered scene and, with --data, on the first --pairs
samples of a dataset (e.g. real 7-Scenes frames): per input, the median |log depth ratio| of the graph's ``depth``
against ``predict``'s default depth (``depth_scale="triangulation"``) and of its ``depth_network`` against
``predict(depth_scale="network")``, the factor between the two (predict's triangulation scale), and the largest
pose and flow differences. Then the latency of both on the rendered scene, interleaved (predict, onnxruntime,
predict, ...) on --threads threads; --repeats 0 skips it.

    .venv/bin/python bench/onnx_export.py [--size 320x256] [--views 2] [--repeats 7] [--threads 2] \\
        [--data ../shared/data/real/7scenes_redkitchen --format 7scenes --option gap=2 --pairs 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import fmnet
from fmnet.cli._evalcommon import parse_options
from fmnet.data import make_dataset
from fmnet.export_onnx import check_inputs_from_dataset, check_onnx, export_onnx, onnx_session, run_onnx
from fmnet.train.config import parse_size


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--weights", default=None, help="default: the shipped weights")
    ap.add_argument("--data", default=None, help="a dataset whose first --pairs samples are checked as well")
    ap.add_argument("--format", default="7scenes")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--pairs", type=int, default=3)
    args = ap.parse_args()
    W, H = parse_size(args.size, "--size")
    torch.set_num_threads(args.threads)
    model = fmnet.load(args.weights)
    s = make_dataset("synthetic", num_views=args.views + 1, size=(W, H), seed=0, length=1)[0]
    src, tgt, K = s["source"][None], s["targets"][None], s["K"][None]
    inputs = [("generated scene (seed 0)", src, tgt, K)]
    if args.data:
        inputs += check_inputs_from_dataset(args.format, args.data, H, W, args.views, limit=args.pairs,
                                            **parse_options(args.option))
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        path = export_onnx(model, Path(d) / "fmd.onnx", width=W, height=H, views=args.views)
        t_export = time.perf_counter() - t0
        report = check_onnx(model, path, inputs)
        t_pt, t_ort = [], []
        if args.repeats > 0:
            sess = onnx_session(path, threads=args.threads)
            model.default_precision = "fp32"  # like for like with the float32 graph
            model.predict(src, tgt, K), run_onnx(sess, src, tgt, K)  # warm-up
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                model.predict(src, tgt, K)
                t_pt.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                run_onnx(sess, src, tgt, K)
                t_ort.append(time.perf_counter() - t0)
    print(f"{W}x{H}, {args.views} target views, {args.threads} threads; export {t_export:.1f} s")
    print("| input | median abs log depth ratio, default depth | same, network scale | predict's scale factor "
          "| max abs R diff | max abs t diff | max abs flow diff (px) |\n|---|---|---|---|---|---|---|")
    for r in report:
        print(f"| {r['name']} | {r['depth_log_ratio_median']:.1e} | {r['depth_network_log_ratio_median']:.1e} | "
              f"{r['depth_scale']:.3g} | {r['R_max_abs']:.1e} | {r['t_max_abs']:.1e} | {r['flow_max_abs']:.1e} |")
    if t_pt:
        print(f"\nmedian of {args.repeats} interleaved runs on the generated scene\n"
              f"| runtime | latency (ms) |\n|---|---|\n| PyTorch predict | {1e3 * np.median(t_pt):.0f} |\n"
              f"| onnxruntime (CPU) | {1e3 * np.median(t_ort):.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
