"""Turn a run's exported weights into the shipped file with inference-only settings changed.

Rebuilds the network of an ``FMD.save`` file with config fields that add no parameters changed (e.g.
``flow.pose_refine_steps``), loads its weights strictly, writes ``--to`` (float16, atomic) and rewrites the
``.json`` record next to it: the new sha256 and size, and a ``post_training`` entry saying what changed.

Usage::

    python bench/ship_weights.py runs/wide5_export/fmd_default.pt --to fmnet/weights/fmd_default.pt \
        --set flow.pose_refine_steps=8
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
    dest = Path(args.to)
    dest.parent.mkdir(parents=True, exist_ok=True)
    model.save(dest, half=True)
    rec_src, rec_dest = src.with_suffix(".json"), dest.with_suffix(".json")
    record = json.loads(rec_src.read_text()) if rec_src.is_file() else {}
    record.update(weights=dest.name, sha256=sha256_of(dest), size_bytes=dest.stat().st_size,
                  post_training={"from": str(src), "from_sha256": sha256_of(src), "changed": changes,
                                 "command": "python bench/ship_weights.py " + " ".join(argv or sys.argv[1:])})
    rec_dest.write_text(json.dumps(record, indent=2))
    for suffix in ("_train.csv", "_val.csv"):
        f = src.with_name(src.stem + suffix)
        if f.is_file() and f.resolve() != dest.with_name(dest.stem + suffix).resolve():
            shutil.copyfile(f, dest.with_name(dest.stem + suffix))
    print(f"wrote {dest} (sha256 {record['sha256'][:12]}) with {changes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
