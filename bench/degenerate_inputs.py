"""Degenerate inputs against real ones: the two checks that fmnet.pipeline uses to flag them, side by side.

1. Detail ratio (``fmnet.pipeline.validity.image_detail_ratio``) of real frames and of 8x8 / 16x16 thumbnails of the
   same frames upscaled 20x bilinearly, at two network sizes (threshold ``MIN_DETAIL_RATIO``).
2. Pure-rotation inlier share (``baselines.classic.translation_observability``) of real pairs (7-Scenes, TUM, KITTI)
   and of pure rotations (the source warped by ``K R K^-1``) and copies (threshold 0.8, COLMAP's
   ``max_H_inlier_ratio``).

Run from the project root: ``.venv/bin/python bench/degenerate_inputs.py`` (about a minute; needs ../shared/data/real).
"""

from __future__ import annotations

import glob
import os

import cv2
import numpy as np
import torch

import fmgeo
from baselines.classic import translation_observability
from fmnet.data import make_dataset
from fmnet.pipeline.validity import MIN_DETAIL_RATIO, image_detail_ratio

REAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "real")


def tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255


def detail_table() -> None:
    files = (sorted(glob.glob(f"{REAL}/7scenes_redkitchen/*.color.*"))[:3]
             + sorted(glob.glob(f"{REAL}/kitti_odometry_stretch/image_l/*.png"))[:2]
             + sorted(glob.glob(f"{REAL}/tum_fr1_xyz_pairs/*/img_prev.png"))
             + sorted(glob.glob(f"{REAL}/middlebury_2003/**/*image*.png", recursive=True))[:2]
             + sorted(glob.glob(f"{REAL}/middlebury_temple_ring/*.png"))[:2])
    print(f"| image | size | real | 8x8 upscaled | 16x16 upscaled |  (threshold {MIN_DETAIL_RATIO})")
    print("|---|---|---|---|---|")
    for f in files:
        im = cv2.imread(f)[:, :, ::-1]
        for size in ((192, 160), (320, 256)):
            row = [image_detail_ratio(tensor(cv2.resize(im, size, interpolation=cv2.INTER_AREA)))]
            for s in (8, 16):
                thumb = cv2.resize(cv2.resize(im, (s, s), interpolation=cv2.INTER_AREA), (20 * s, 20 * s),
                                   interpolation=cv2.INTER_LINEAR)
                row.append(image_detail_ratio(tensor(cv2.resize(thumb, size, interpolation=cv2.INTER_AREA))))
            print(f"| {os.path.basename(f)} | {size[0]}x{size[1]} | " + " | ".join(f"{v:.3f}" for v in row) + " |")


def rotation_table() -> None:
    size = (640, 480)
    sets = {"7scenes": make_dataset("7scenes", f"{REAL}/7scenes_redkitchen", size=size, gap=2, stride=12),
            "tum": make_dataset("tum", f"{REAL}/tum_fr1_xyz_pairs", size=size),
            "kitti": make_dataset("kitti", f"{REAL}/kitti_odometry_stretch", size=(1216, 368), gap=2, stride=10)}
    print("\n| pair | kind | rotation inlier share | observable |")
    print("|---|---|---|---|")
    for name, ds in sets.items():
        for i in range(min(len(ds), 6)):
            s = ds[i]
            o = translation_observability(s["source"], s["targets"][0], s["K"].double())
            r = o["rotation_inlier_ratio"]
            print(f"| {name} {i} | real motion | {'-' if r is None else f'{r:.3f}'} | {o['observable']} |")
    ds = sets["7scenes"]
    for i, (deg, axis) in enumerate([(3, (0, 1, 0)), (6, (1, 0, 0)), (8, (0.3, 1, 0.1)), (2, (0, 0, 1))]):
        s = ds[i]
        K = s["K"].double()
        a = torch.tensor(axis, dtype=torch.float64)
        R = fmgeo.axis_angle_to_matrix(a / a.norm() * np.radians(deg)).numpy()
        img = s["source"].permute(1, 2, 0).numpy()
        turned = cv2.warpPerspective(img, K.numpy() @ R @ np.linalg.inv(K.numpy()), size,
                                     borderMode=cv2.BORDER_REFLECT)
        o = translation_observability(s["source"], torch.from_numpy(turned).permute(2, 0, 1), K)
        print(f"| 7scenes {i} | pure rotation {deg} deg | {o['rotation_inlier_ratio']:.3f} | {o['observable']} |")
        o = translation_observability(s["source"], s["source"].clone(), K)
        print(f"| 7scenes {i} | copy | {o['rotation_inlier_ratio']:.3f} | {o['observable']} |")


if __name__ == "__main__":
    torch.set_num_threads(1)
    detail_table()
    rotation_table()
