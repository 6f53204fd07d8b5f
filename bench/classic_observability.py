"""The classic pipeline's observability check (pure-rotation model selection) against wide-baseline real pairs.

``baselines.classic.PoseConfig`` refuses a pair (reason ``"rotation"``) when one pure rotation explains at least
``max_rotation_inlier_ratio`` of the RANSAC consensus within ``rotation_threshold`` px. This script measures, for a
grid of both settings, how many pairs each setting refuses and the pose errors with ``fmd compare``'s failure
penalty (a refused pair scores ``fmnet.evaluate.PENALTY_DEG`` = 180 deg in rotation and translation), on

- ``wide``: real pairs with a 30-70 deg rotation: 7-Scenes redkitchen frames ``gap`` listed frames apart (the
  ``--option gap=...`` of ``fmd compare --format 7scenes``) and Middlebury temple-ring views (calibrated K, R, t);
- ``other``: the 7-Scenes pairs of the same gap with less than 30 deg of rotation;
- ``pure``: pure rotations (a source warped by ``K R K^-1``, 3-20 deg), which the check exists to refuse: a
  setting that answers them returns a translation the images do not determine.

Each pair runs the model selection once per ``rotation_threshold`` (``translation_observability``) and the pose
once with the check off (``max_rotation_inlier_ratio = 1``); a setting's refusals follow from the ratios.

Run from the project root (about 5 minutes at 320x256 on 2 cores; needs ../shared/data/real):
``nice -n 5 .venv/bin/python bench/classic_observability.py --size 320x256``
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import logging
import os

import cv2
import numpy as np
import torch
from tqdm import tqdm

import fmgeo
from baselines.classic import ClassicFailure, PoseConfig, estimate_two_view, sift_features, translation_observability
from fmnet.data import make_dataset, resize_crop
from fmnet.evaluate import PENALTY_DEG

REAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "real")
RATIOS = (0.8, 0.9, 0.95, 0.98, 1.0)
PIXELS = (0.5, 1.0, 2.0)
log = logging.getLogger("bench.classic_observability")


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def seven_scenes_pairs(size: tuple[int, int], gap: int) -> list[dict]:
    ds = make_dataset("7scenes", f"{REAL}/7scenes_redkitchen", size=size, gap=gap, with_flow=False)
    pairs = []
    for i in range(len(ds)):
        s = ds[i]
        T = s["T_tgt_src"][0].double().numpy()
        rot = _angle(T[:3, :3])
        pairs.append({"name": s["name"], "set": "wide" if 30 <= rot <= 70 else "other" if rot < 30 else "wider",
                      "source": s["source"], "target": s["targets"][0], "K": s["K"].double(), "T": T, "rot": rot})
    return pairs


def temple_pairs(size: tuple[int, int]) -> list[dict]:
    root = f"{REAL}/middlebury_temple_ring"
    lines = open(f"{root}/templeSR_par.txt").read().split("\n")
    cams = []
    for line in lines[1:int(lines[0]) + 1]:
        v = line.split()
        K = np.array(v[1:10], float).reshape(3, 3)
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = np.array(v[10:19], float).reshape(3, 3), np.array(v[19:22], float)
        img = cv2.imread(f"{root}/{v[0]}")[:, :, ::-1].astype(np.float32) / 255
        img, Ks, _ = resize_crop(img, K, size)
        cams.append((v[0], torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1), Ks, w2c))
    pairs = []
    for i in range(len(cams)):
        for j in range(i + 1, len(cams)):
            T = cams[j][3] @ np.linalg.inv(cams[i][3])  # T_tgt_src from world-to-camera poses
            rot = _angle(T[:3, :3])
            if 30 <= rot <= 70 and np.linalg.norm(T[:3, 3]) > 1e-6:
                pairs.append({"name": f"temple {cams[i][0]}-{cams[j][0]}", "set": "wide", "source": cams[i][1],
                              "target": cams[j][1], "K": torch.as_tensor(cams[i][2], dtype=torch.float64), "T": T,
                              "rot": rot})
    return pairs


def pure_rotations(pairs: list[dict], size: tuple[int, int]) -> list[dict]:
    rng = np.random.default_rng(0)
    out = []
    for k, p in enumerate(pairs[:: max(1, len(pairs) // 10)][:10]):
        deg = float(rng.uniform(3, 20))
        axis = rng.normal(size=3)
        axis[2] *= 0.3
        R = fmgeo.axis_angle_to_matrix(torch.from_numpy(axis / np.linalg.norm(axis) * np.radians(deg))).numpy()
        K = p["K"].numpy()
        img = p["source"].permute(1, 2, 0).numpy()
        turned = cv2.warpPerspective(img, K @ R @ np.linalg.inv(K), size, borderMode=cv2.BORDER_REFLECT)
        T = np.eye(4)
        T[:3, :3] = R
        out.append({"name": f"pure {deg:.1f} deg of {p['name']}", "set": "pure", "source": p["source"],
                    "target": torch.from_numpy(turned).permute(2, 0, 1), "K": p["K"], "T": T, "rot": deg})
    return out


def measure(pair: dict) -> dict:
    config = PoseConfig()
    feats = sift_features(pair["source"], config.sift)
    ratios = {}
    for px in PIXELS:
        o = translation_observability(pair["source"], pair["target"], pair["K"],
                                      dataclasses.replace(config, rotation_threshold=px), features_src=feats)
        ratios[px] = o["rotation_inlier_ratio"]
    rot_err = trans_err = None
    reason = None
    try:
        geo = estimate_two_view(pair["source"], pair["target"], pair["K"],
                                dataclasses.replace(config, max_rotation_inlier_ratio=1.0), features_src=feats)
        R_gt, t_gt = torch.from_numpy(pair["T"][:3, :3]), torch.from_numpy(pair["T"][:3, 3])
        rot_err = float(fmgeo.rotation_error_deg(geo.R.double()[None], R_gt[None]))
        if float(t_gt.norm()) > 1e-9:
            trans_err = float(fmgeo.translation_error_deg(geo.t.double()[None], t_gt[None]))
    except ClassicFailure as exc:
        reason = exc.reason
    return {"name": pair["name"], "set": pair["set"], "rot": pair["rot"], "ratios": ratios, "rot_err": rot_err,
            "trans_err": trans_err, "failure": reason}


def table(records: list[dict]) -> str:
    rows = ["| max_rotation_inlier_ratio | rotation_threshold px | wide refused | wide rot err (med / mean) | "
            "wide trans err (med / mean) | other refused | other trans err (med) | pure rotations refused |",
            "|---|---|---|---|---|---|---|---|"]
    for ratio in RATIOS:
        for px in PIXELS if ratio < 1.0 else PIXELS[:1]:
            cells = {}
            for name in ("wide", "other", "pure"):
                rec = [r for r in records if r["set"] == name]
                refused = [r["ratios"][px] is not None and r["ratios"][px] >= ratio for r in rec]
                rot = [PENALTY_DEG if ref or r["rot_err"] is None else r["rot_err"] for r, ref in zip(rec, refused)]
                trans = [PENALTY_DEG if ref or r["trans_err"] is None else r["trans_err"]
                         for r, ref in zip(rec, refused) if name != "pure"]
                cells[name] = (sum(refused), len(rec), rot, trans)
            w, o, p = cells["wide"], cells["other"], cells["pure"]

            def mm(v: list[float]) -> str:
                return f"{np.median(v):.1f} / {np.mean(v):.1f}" if v else "-"

            label = "off (1.0)" if ratio >= 1.0 else f"{ratio:g}"
            rows.append(f"| {label} | {'-' if ratio >= 1.0 else f'{px:g}'} | {w[0]}/{w[1]} | {mm(w[2])} | "
                        f"{mm(w[3])} | {o[0]}/{o[1]} | {np.median(o[3]) if o[3] else float('nan'):.1f} | "
                        f"{p[0]}/{p[1]} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="320x256", help="image size WxH (fmd compare's default 320x256)")
    ap.add_argument("--gap", type=int, default=10, help="7-Scenes gap in listed frames (--option gap=...)")
    ap.add_argument("--json", help="write the per-pair records here")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO)
    size = tuple(int(v) for v in args.size.split("x"))
    torch.set_num_threads(1)
    real = seven_scenes_pairs(size, args.gap) + temple_pairs(size)
    pairs = real + pure_rotations([p for p in real if p["set"] == "wide"], size)
    records = [measure(p) for p in tqdm(pairs, desc="pairs", disable=args.quiet)]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1)
    counts = {k: sum(r["set"] == k for r in records) for k in ("wide", "other", "wider", "pure")}
    print(f"size {args.size}, 7-Scenes gap {args.gap}: {counts}; failures with the check off: "
          f"{sum(r['failure'] is not None for r in records if r['set'] == 'wide')} wide")
    print(table(records))


if __name__ == "__main__":
    main()
