"""The photometric checks of fmnet.photometric on the shipped network's flow: overlap and the pure-rotation test.

Pairs: real pairs of one scene (7-Scenes frames 2 and 4 listed frames apart, the TUM pairs), a generated scene with
two targets (``make_dataset("synthetic")``), pure rotations (a source warped by ``K R K^-1``, 4-8 deg), and pairs
that show nothing in common: a 7-Scenes kitchen frame against a TUM office frame, two random-noise images, two
uniform grey images. For each: the network's valid fraction (``FMD.predict`` before this check, i.e. its parallax
validity alone), the overlap (``flow_overlap``), the rotation-warp / flow-warp error ratio
(``rotation_photometric_ratio``), the share of pixels one rotation explains within 1 px, and the flow-only model
selection (``fmgeo.degeneracy_from_flow`` with the network's pose).

Run from the project root (about 10 minutes on a loaded 2-core machine; needs ../shared/data/real for the real pairs):
``nice -n 5 .venv/bin/python bench/photometric_checks.py``
"""

from __future__ import annotations

import argparse
import glob
import logging
import os

import cv2
import numpy as np
import torch
from tqdm import tqdm

import fmgeo
import fmnet
from fmnet.data import make_dataset
from fmnet.model import parallax_validity
from fmnet.photometric import flow_overlap, rotation_photometric_ratio

REAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "real")
SIZE = (320, 240)


def _tensor(img: np.ndarray) -> torch.Tensor:
    img = cv2.resize(img, SIZE, interpolation=cv2.INTER_AREA) if img.shape[1] != SIZE[0] else img
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255


def _read(path: str) -> np.ndarray:
    return np.ascontiguousarray(cv2.imread(path)[:, :, ::-1])


def _turn(img: np.ndarray, K: np.ndarray, deg: float, axis) -> np.ndarray:
    a = np.asarray(axis, float)
    R = fmgeo.axis_angle_to_matrix(torch.from_numpy(a / np.linalg.norm(a) * np.radians(deg))).numpy()
    return cv2.warpPerspective(img, K @ R @ np.linalg.inv(K), (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)


def cases() -> list[tuple[str, str, torch.Tensor, torch.Tensor, torch.Tensor]]:
    out = []
    sample = make_dataset("synthetic", num_views=3, size=SIZE, seed=0, length=1)[0]
    K = sample["K"].double()
    src = sample["source"]
    for i, tgt in enumerate(sample["targets"]):
        out.append(("same scene", f"generated scene, target {i}", src, tgt, K))
    img = np.ascontiguousarray((src.permute(1, 2, 0).numpy() * 255).astype(np.uint8))
    out.append(("pure rotation", "generated scene, 8 deg", src, _tensor(_turn(img, K.numpy(), 8, (0, 1, 0.15))), K))
    out.append(("pure rotation", "generated scene, 4 deg", src, _tensor(_turn(img, K.numpy(), 4, (0.3, 1, 0))), K))
    g = torch.Generator().manual_seed(0)
    out.append(("unrelated", "random noise", torch.rand(3, SIZE[1], SIZE[0], generator=g),
                torch.rand(3, SIZE[1], SIZE[0], generator=g), K))
    out.append(("unrelated", "uniform grey", torch.full((3, SIZE[1], SIZE[0]), 0.5),
                torch.full((3, SIZE[1], SIZE[0]), 0.5), K))
    kitchen = sorted(glob.glob(f"{REAL}/7scenes_redkitchen/*.color.jpg"))
    tum = sorted(glob.glob(f"{REAL}/tum_fr1_xyz_pairs/case_*/img_*.png"))
    if kitchen and tum:
        s = 0.5
        K7 = torch.tensor([[585 * s, 0, 320 * s - 0.5], [0, 585 * s, 240 * s - 0.5], [0, 0, 1]], dtype=torch.float64)
        Kt = torch.tensor([[525 * s, 0, 319.5 * s - 0.25], [0, 525 * s, 239.5 * s - 0.25], [0, 0, 1]],
                          dtype=torch.float64)
        for i, gap in ((0, 2), (30, 2), (60, 4), (80, 4)):
            out.append(("same scene", f"7-Scenes {i} -> {i + gap}", _tensor(_read(kitchen[i])),
                        _tensor(_read(kitchen[i + gap])), K7))
        for case in sorted(glob.glob(f"{REAL}/tum_fr1_xyz_pairs/case_*")):
            out.append(("same scene", f"TUM {os.path.basename(case)}", _tensor(_read(f"{case}/img_prev.png")),
                        _tensor(_read(f"{case}/img_curr.png")), Kt))
        small = cv2.resize(_read(kitchen[0]), SIZE, interpolation=cv2.INTER_AREA)
        out.append(("pure rotation", "7-Scenes 0, 6 deg", _tensor(small), _tensor(_turn(small, K7.numpy(), 6,
                                                                                      (0.2, 1, 0))), K7))
        for k, t in ((0, tum[0]), (50, tum[-1])):
            out.append(("unrelated", f"7-Scenes {k} vs TUM {os.path.basename(os.path.dirname(t))}",
                        _tensor(_read(kitchen[k])), _tensor(_read(t)), K7))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=None, help="FMD weights (default: the shipped file)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(2)
    model = fmnet.load(args.weights)
    rows = ["| kind | pair | parallax-valid | overlap | rotation / flow warp error | rotation within 1 px | "
            "flow-only model selection |", "|---|---|---|---|---|---|---|"]
    for kind, name, src, tgt, K in tqdm(cases(), disable=args.quiet):
        res = model.predict(src[None], tgt[None, None], K[None].float())
        flow = res.flows[:, 0]
        v, _ = parallax_validity(res.flows, K[None].float(), res.R, res.t)
        _, overlap = flow_overlap(src[None], tgt[None], flow)
        ratio, R = rotation_photometric_ratio(src[None], tgt[None], flow, K[None])
        H, W = flow.shape[-2:]
        hom = torch.cat([fmgeo.pixel_grid(H, W, dtype=torch.float64).flatten(2)[0], torch.ones(1, H * W,
                                                                                               dtype=torch.float64)])
        Kinv = torch.linalg.inv(K)
        x1 = (Kinv @ hom)[:2].T[None]
        x2 = (Kinv @ (hom + torch.cat([flow[0].double().flatten(1), torch.zeros(1, H * W, dtype=torch.float64)])))
        e = fmgeo.rotation_transfer_error(x1, x2[:2].T[None], R.double())[0] * float(K[0, 0])
        deg = fmgeo.degeneracy_from_flow(flow.double(), K[None], res.R[:, 0].double(), res.t[:, 0].double())
        rows.append(f"| {kind} | {name} | {float(v.float().mean()):.2f} | {float(overlap[0]):.2f} | "
                    f"{float(ratio[0]):.2f} | {float((e < 1).double().mean()):.2f} | {deg.kind[0]} "
                    f"(H/E {float(deg.homography_ratio[0]):.2f}) |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
