"""Frames per second of the synthetic scene generator (renderer alone and full training sample with GT flow).

Usage:
    python bench/generator.py                 # 320x256, 2 and 4 views, 12 scenes each
    python bench/generator.py --size 640x480 --scenes 6 --views 2

Prints a table: scenes, views, wall and CPU seconds, frames/s of ``SceneGenerator.frames`` (camera placement, shadow map,
rendering) and of ``SceneGenerator.sample`` (the same plus relative poses, GT flow and occlusion test), and of
``fmd generate``'s per-scene work (frames plus PNG encoding), single process; then full samples through a
``DataLoader`` with worker processes (wall clock). The texture bank is built once before timing. The generator
runs torch single-threaded (see ``SceneGenerator``), so one process uses one core.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np
import torch

from torch.utils.data import DataLoader

from fmnet.data import GeneratorConfig, SceneGenerator, SyntheticDataset, scene_seed


def _parse_size(text: str):
    w, h = text.lower().split("x")
    return int(w), int(h)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="320x256", help="image size WxH (default 320x256)")
    parser.add_argument("--scenes", type=int, default=12, help="scenes per configuration (default 12)")
    parser.add_argument("--views", type=int, nargs="+", default=[2, 4], help="views per scene (default 2 4)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2,
                        help="DataLoader worker processes for the wall-clock row (0 skips it; default 2)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    size = _parse_size(args.size)
    t0 = time.perf_counter()
    SceneGenerator(GeneratorConfig(size=size))
    bank_s = time.perf_counter() - t0
    print(f"texture bank (built once per process): {bank_s:.2f} s; torch threads: {torch.get_num_threads()}")
    print(f"load average at start: {os.getloadavg()[0]:.2f} (other processes share the 2 cores)")
    print("| size | views | scenes | what | wall s | frames/s (wall) | CPU s | frames/s per core (CPU) |")
    print("|---|---|---|---|---|---|---|---|")
    for views in args.views:
        gen = SceneGenerator(GeneratorConfig(size=size, num_views=views))
        seeds = [scene_seed(args.seed, i) for i in range(args.scenes)]
        gen.frames(seeds[0])  # warm-up
        for what in ("frames", "sample", "frames+png"):
            t0 = time.perf_counter()
            c0 = time.process_time()
            for s in seeds:
                if what == "frames":
                    gen.frames(s)
                elif what == "sample":
                    gen.sample(s)
                else:
                    fr = gen.frames(s)
                    for img in fr.images:
                        rgb = (img.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
                        cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            dt = time.perf_counter() - t0
            dc = time.process_time() - c0
            n = len(seeds) * views
            print(f"| {size[0]}x{size[1]} | {views} | {len(seeds)} | {what} | {dt:.2f} | {n / dt:.1f} | {dc:.2f} "
                  f"| {n / dc:.1f} |")
        if args.workers:
            # full training samples through a DataLoader with worker processes (wall clock, both cores)
            ds = SyntheticDataset(len(seeds) * args.workers, num_views=views, size=size, seed=args.seed)
            loader = DataLoader(ds, batch_size=1, num_workers=args.workers, persistent_workers=False)
            it = iter(loader)
            next(it)  # worker start-up and texture bank are not timed
            t0 = time.perf_counter()
            count = 0
            for _ in it:
                count += 1
            dt = time.perf_counter() - t0
            print(f"| {size[0]}x{size[1]} | {views} | {count} | DataLoader sample, {args.workers} workers | {dt:.2f} "
                  f"| {count * views / dt:.1f} | - | - |")


if __name__ == "__main__":
    main()
