"""``fmd generate``: render a synthetic SfM dataset with ground truth in the GTA-SfM layout."""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import time
from pathlib import Path
from typing import Optional, Tuple

from tqdm import tqdm

__all__ = ["add_parser", "run", "parse_size"]

logger = logging.getLogger("fmd.generate")

EXAMPLES = """examples:
  fmd generate --out data/synth --scenes 100 --views 2 --size 320x256 --seed 0
  fmd generate --out data/synth5 --scenes 1000 --views 5 --workers 2 --quiet
  fmd generate --out data/rooms --scenes 50 --kinds room --fov 60 60 --no-shadows

Each scene k is written to DIR/scene_XXXXXX.hdf5 (image_i PNG bytes, K_i, pose_i camera-to-world, depth_i
z-depth in metres, 0 = sky) and is a function of (--seed, k) only, so runs with the same seed agree and an
interrupted run can be continued with --skip-existing. Read it with fmnet.data.make_dataset("gta", DIR).
"""


def parse_size(text: str) -> Tuple[int, int]:
    """Parse ``WxH`` (e.g. ``320x256``) into ``(W, H)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 320x256, got {text!r}") from None
    if w < 8 or h < 8:
        raise argparse.ArgumentTypeError(f"size must be at least 8x8, got {text!r}")
    from fmnet.data.config import MAX_PIXELS, MAX_SIZE

    if w > MAX_SIZE[0] or h > MAX_SIZE[1] or w * h > MAX_PIXELS:
        raise argparse.ArgumentTypeError(f"size {text!r} is too large: at most {MAX_SIZE[0]} pixels per side and "
                                         f"{MAX_PIXELS / 1e6:.1f} megapixels (4096x4096)")
    return w, h


def add_parser(subparsers, name: str = "generate", help: Optional[str] = None) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help=help, description=help or __doc__, epilog=EXAMPLES,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="output folder (created)")
    p.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    p.add_argument("--views", type=int, default=2, help="views per scene: 1 source + VIEWS-1 targets (default 2)")
    p.add_argument("--size", type=parse_size, default=(320, 256), help="image size WxH (default 320x256)")
    p.add_argument("--seed", type=int, default=0, help="base seed; scene k uses SeedSequence([seed, k]) (default 0)")
    p.add_argument("--kinds", nargs="+", choices=["room", "street", "field"], default=None,
                   help="scene kinds to draw from (default all)")
    p.add_argument("--fov", nargs=2, type=float, metavar=("MIN", "MAX"), default=None,
                   help="horizontal field of view range in degrees (default 50 75)")
    p.add_argument("--baseline", nargs=2, type=float, metavar=("MIN", "MAX"), default=None,
                   help="target translation as a fraction of the viewing distance (default 0.05 0.35)")
    p.add_argument("--motions", nargs="+", choices=["forward", "sideways", "orbit", "roll", "random"],
                   default=None, help="camera motion kinds (default all)")
    p.add_argument("--no-shadows", action="store_true", help="render without cast shadows")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--skip-existing", action="store_true", help="keep scene files that already exist")
    p.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    p.set_defaults(func=run)
    return p


def _config(args):
    from fmnet.data.config import GeneratorConfig

    changes = {"size": tuple(args.size), "num_views": int(args.views), "shadows": not args.no_shadows}
    if args.kinds:
        changes["scene_kinds"] = tuple(args.kinds)
    if args.fov:
        changes["fov_deg"] = tuple(args.fov)
    if args.baseline:
        changes["baseline"] = tuple(args.baseline)
    if args.motions:
        changes["motions"] = tuple(args.motions)
    return GeneratorConfig(**changes)


_WORKER = {}


def _init_worker(config, seed: int, out: str) -> None:
    import torch

    from fmnet.data.generator import SceneGenerator

    torch.set_num_threads(1)
    _WORKER.update(gen=SceneGenerator(config), seed=seed, out=out)


def _scene(index: int) -> Tuple[int, str, int]:
    from fmnet.data.generator import scene_seed
    from fmnet.data.gta import write_gta_file

    gen, seed, out = _WORKER["gen"], _WORKER["seed"], _WORKER["out"]
    s = scene_seed(seed, index)
    fr = gen.frames(s)
    path = Path(out) / f"scene_{index:06d}.hdf5"
    tmp = path.with_suffix(".tmp")
    write_gta_file(tmp, fr.images, fr.K, fr.cam2world, fr.depths,
                   attrs={"seed": seed, "index": index, "scene_seed": s, "kind": fr.kind,
                          "motions": ",".join(fr.motions), "generator": "fmd generate"})
    tmp.replace(path)
    return index, fr.kind, fr.images.shape[0]


def run(args) -> int:
    if args.scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {args.scenes}")
    if args.views < 1:
        raise ValueError(f"--views must be >= 1, got {args.views}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    config = _config(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [k for k in range(args.scenes)
            if not (args.skip_existing and (out / f"scene_{k:06d}.hdf5").is_file())]
    (out / "generator.json").write_text(json.dumps({"seed": args.seed, "scenes": args.scenes,
                                                    "config": config.to_dict()}, indent=1))
    logger.info("rendering %d scene(s) of %d view(s) at %dx%d into %s (%d already there)", len(todo), args.views,
                config.size[0], config.size[1], out, args.scenes - len(todo))
    t0 = time.perf_counter()
    kinds = {}
    bar = tqdm(total=len(todo), unit="scene", disable=args.quiet, desc="generate")
    if args.workers == 1:
        _init_worker(config, args.seed, str(out))
        results = map(_scene, todo)
        pool = None
    else:
        pool = mp.get_context("spawn").Pool(args.workers, initializer=_init_worker,
                                            initargs=(config, args.seed, str(out)))
        results = pool.imap_unordered(_scene, todo)
    t_first = None
    try:
        for _, kind, _ in results:
            if t_first is None:
                t_first = time.perf_counter()
            kinds[kind] = kinds.get(kind, 0) + 1
            bar.update(1)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
    t_end = time.perf_counter()
    frames = len(todo) * args.views
    rate = ""
    if len(todo) > 1 and t_first is not None:  # after the first scene: excludes start-up and texture bank
        rate = f", {(len(todo) - 1) * args.views / max(t_end - t_first, 1e-9):.1f} frames/s after start-up"
    logger.info("wrote %d scene(s) (%s), %d frames in %.1f s%s", len(todo),
                ", ".join(f"{k}: {v}" for k, v in sorted(kinds.items())), frames, t_end - t0, rate)
    return 0
