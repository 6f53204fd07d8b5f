"""Turn a run's exported weights into the shipped file with inference-only settings changed.

Rebuilds the network of an ``FMD.save`` file with config fields that add no parameters changed (e.g.
``flow.pose_refine_steps``), loads its weights strictly, writes ``--to`` (float16, atomic) and rewrites the
``.json`` record next to it: the new sha256 and size, and a ``post_training`` entry saying what changed.

``--depth-from OTHER.pt`` takes the depth network's weights from another file of the same configuration (the
flow-motion network stays the run's): for a run whose later depth stages made the depth worse than an earlier
run's (docs/experiments.md, run 9). The record says so.

Usage::

    python bench/ship_weights.py runs/wide5_export/fmd_default.pt --to fmnet/weights/fmd_default.pt \
        --set flow.pose_refine_steps=8
    python bench/ship_weights.py runs/run9.pt --depth-from runs/run7.pt --to fmnet/weights/fmd_default.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

import torch

import fmnet
from fmnet.checkpoint import read_checkpoint
from fmnet.train import sha256_of


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("weights")
    p.add_argument("--to", required=True)
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.KEY=INT")
    p.add_argument("--depth-from", metavar="OTHER", help="FMD.save file of the same configuration whose depth "
                   "network replaces this one's")
    args = p.parse_args(argv)
    src = Path(args.weights)
    ck = read_checkpoint(src)
    cfg = fmnet.FMDConfig.from_dict(ck["config"])
    changes = {}
    for item in args.sets:
        key, value = item.split("=", 1)
        section, field = key.split(".")
        sub = getattr(cfg, section)
        cfg = cfg.replace(**{section: dataclasses.replace(sub, **{field: type(getattr(sub, field))(value)})})
        changes[key] = getattr(getattr(cfg, section), field)
    model = fmnet.FMD(cfg)
    model.load_state_dict({k: v.float() for k, v in ck["state_dict"].items()}, strict=True)
    depth_from = None
    if args.depth_from:
        other = read_checkpoint(Path(args.depth_from))
        other_cfg = fmnet.FMDConfig.from_dict(other["config"])
        if other_cfg.depth != cfg.depth or other_cfg.tri != cfg.tri:
            raise SystemExit(f"--depth-from {args.depth_from}: its depth network has another configuration")
        prefix = "depth_net."
        depth_state = {k[len(prefix):]: v.float() for k, v in other["state_dict"].items() if k.startswith(prefix)}
        model.depth_net.load_state_dict(depth_state, strict=True)
        depth_from = {"from": str(args.depth_from), "sha256": sha256_of(Path(args.depth_from))}
    dest = Path(args.to)
    dest.parent.mkdir(parents=True, exist_ok=True)
    model.save(dest, half=True)
    rec_src, rec_dest = src.with_suffix(".json"), dest.with_suffix(".json")
    record = json.loads(rec_src.read_text()) if rec_src.is_file() else {}
    record.update(weights=dest.name, sha256=sha256_of(dest), size_bytes=dest.stat().st_size,
                  post_training={"from": str(src), "from_sha256": sha256_of(src), "changed": changes,
                                 "command": "python bench/ship_weights.py " + " ".join(argv or sys.argv[1:])})
    if depth_from:
        record["post_training"]["depth_net_from"] = depth_from
    rec_dest.write_text(json.dumps(record, indent=2))
    for suffix in ("_train.csv", "_val.csv"):
        f = src.with_name(src.stem + suffix)
        if f.is_file() and f.resolve() != dest.with_name(dest.stem + suffix).resolve():
            shutil.copyfile(f, dest.with_name(dest.stem + suffix))
    print(f"wrote {dest} (sha256 {record['sha256'][:12]}) with {changes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
