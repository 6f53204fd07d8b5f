"""ONNX export of the shipped weights: onnxruntime vs FMD.predict, depth agreement and latency side by side.

Exports at --size with --views targets, runs both on the same rendered scene, interleaved (predict, onnxruntime,
predict, ...) on --threads threads, and prints the median |log depth ratio| and the median latencies.

    .venv/bin/python bench/onnx_export.py [--size 320x256] [--views 2] [--repeats 7] [--threads 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import fmnet
from fmnet.data import make_dataset
from fmnet.export_onnx import compare_with_predict, export_onnx, onnx_session, run_onnx
from fmnet.train.config import parse_size


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    W, H = parse_size(args.size, "--size")
    torch.set_num_threads(args.threads)
    model = fmnet.load()
    s = make_dataset("synthetic", num_views=args.views + 1, size=(W, H), seed=0, length=1)[0]
    src, tgt, K = s["source"][None], s["targets"][None], s["K"][None]
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        path = export_onnx(model, Path(d) / "fmd.onnx", width=W, height=H, views=args.views)
        t_export = time.perf_counter() - t0
        err = compare_with_predict(model, path, src, tgt, K)
        sess = onnx_session(path, threads=args.threads)
        model.predict(src, tgt, K), run_onnx(sess, src, tgt, K)  # warm-up
        t_pt, t_ort = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            model.predict(src, tgt, K)
            t_pt.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            run_onnx(sess, src, tgt, K)
            t_ort.append(time.perf_counter() - t0)
    print(f"{W}x{H}, {args.views} target views, {args.threads} threads, median of {args.repeats} interleaved runs")
    print(f"export {t_export:.1f} s; median |log depth ratio| {err['depth_log_ratio_median']:.2e}; "
          f"max |R diff| {err['R_max_abs']:.1e}; max |flow diff| {err['flow_max_abs']:.1e} px")
    print(f"| runtime | latency (ms) |\n|---|---|\n| PyTorch predict | {1e3 * np.median(t_pt):.0f} |\n"
          f"| onnxruntime (CPU) | {1e3 * np.median(t_ort):.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
