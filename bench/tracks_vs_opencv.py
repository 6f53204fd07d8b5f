"""Benchmark: ``fmnet.tracks`` (torch) against OpenCV's corners and pyramidal Lucas-Kanade, side by side.

For real pairs of the shared sets (7-Scenes, HoloLens, KITTI, the NeRF fox; the first frames of each, one pair per
set at its own size), the shipped network's flow (``FMD.predict(pose_refine="none")``) starts both trackers:

- ``fmnet.tracks.tracks_from_flow`` (predict's defaults: 500 corners, 15x15 windows, 10 steps a level) with its
  torch steps (``backend="torch"``) and with OpenCV's (``backend="opencv"``, predict's where OpenCV is installed:
  its own corners, OpenCV's Lucas-Kanade);
- OpenCV: ``goodFeaturesToTrack`` (500 corners, quality 0.005, min distance 3, block 7) and
  ``calcOpticalFlowPyrLK`` forward and back (15x15, the same levels, 10 steps or 0.01 px, started at corner + flow),
  with the same checks (round trip 0.5 px, reach, inside the image).

Columns: wall time of each (median of ``--rounds`` after a warm-up, one process, ``--threads`` torch / OpenCV
threads), the tracks kept, and where both track OpenCV's corners (fmnet.tracks run on OpenCV's corners through its
internal tracker), the median and 90th percentile of the distance between the two trackers' end points.

Usage:
    python bench/tracks_vs_opencv.py --threads 1 --rounds 5
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
PAIRS = {  # set: (frame a, frame b, fx, fy, cx, cy)
    "7-Scenes 640x480": ("7scenes_redkitchen/frame-000000.color.jpg", "7scenes_redkitchen/frame-000020.color.jpg",
                         585.0, 585.0, 320.0, 240.0),
    "fox 1080x1920": ("nerf_fox_instant_ngp/images/0001.jpg", "nerf_fox_instant_ngp/images/0002.jpg",
                      None, None, None, None),
}


def _grey_u8(img) -> np.ndarray:
    a = (img.clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()
    return np.ascontiguousarray(a @ np.array([0.299, 0.587, 0.114])).round().clip(0, 255).astype(np.uint8)


def _opencv(src: np.ndarray, tgt: np.ndarray, flow: np.ndarray, levels: int, reach: float,
            corners: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    if corners is None:
        p0 = cv2.goodFeaturesToTrack(src, maxCorners=500, qualityLevel=0.005, minDistance=3, blockSize=7)
        if p0 is None:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
        p0 = p0.reshape(-1, 2).astype(np.float32)
    else:
        p0 = corners.astype(np.float32)
    H, W = src.shape
    h, w = flow.shape[1:]
    xi = np.clip(np.round((p0[:, 0] + 0.5) * w / W - 0.5).astype(int), 0, w - 1)
    yi = np.clip(np.round((p0[:, 1] + 0.5) * h / H - 0.5).astype(int), 0, h - 1)
    init = p0 + (flow[:, yi, xi].T * np.array([W / w, H / h])).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.01)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(src, tgt, p0, init.copy(), winSize=(15, 15), maxLevel=levels,
                                         criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    back, stb, _ = cv2.calcOpticalFlowPyrLK(tgt, src, p1, p0.copy(), winSize=(15, 15), maxLevel=levels,
                                            criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    ok = (st.ravel() == 1) & (stb.ravel() == 1) & (np.linalg.norm(back - p0, axis=1) < 0.5)
    ok &= np.linalg.norm(p1 - init, axis=1) < reach
    ok &= (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
    return p0[ok], p1[ok]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()

    import cv2
    import torch
    from PIL import Image

    import fmnet
    import fmnet.tracks as T
    from fmnet.data import make_dataset

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    model = fmnet.load()
    fox = make_dataset("nerf", REAL / "nerf_fox_instant_ngp", num_views=2, size=(1080, 1920))[0] \
        if (REAL / "nerf_fox_instant_ngp").is_dir() else None
    print(f"tracking from the shipped network's flow, {args.threads} thread(s), median of {args.rounds} rounds")
    print("| pair | fmnet.tracks, torch ms | fmnet.tracks, opencv ms | OpenCV alone ms | torch / OpenCV alone | "
          "tracks kept (torch / OpenCV alone) | end points apart on OpenCV's corners, median / p90 px |")
    print("|---|---:|---:|---:|---:|---|---|")
    for name, (fa, fb, fx, fy, cx, cy) in PAIRS.items():
        if fx is None:
            if fox is None:
                continue
            a, b, K = fox["source"], fox["targets"][0], fox["K"]
        else:
            if not (REAL / fa).is_file():
                continue
            a, b = [torch.from_numpy(np.array(Image.open(REAL / f).convert("RGB"))).permute(2, 0, 1).float() / 255
                    for f in (fa, fb)]
            K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        r = model.predict(a[None], b[None, None], K[None], pose_refine="none")
        flow = r.flows[0, 0]
        H, W = a.shape[-2:]
        # the flow at the network's size, as predict's tracks see it (predict hands them its working-size flow)
        import torch.nn.functional as F

        from fmnet.model import _working_size
        w, h = _working_size("auto", W, H, model.working_pixels)
        small = F.interpolate(flow[None], size=(h, w), mode="bilinear", align_corners=False)[0] * torch.tensor(
            [w / W, h / H]).view(2, 1, 1)
        ratio = max(1.0, H / h, W / w)
        levels = max(1, round(np.log2(ratio)))
        reach = 8.0 * max(1.0, ratio / 2.0)
        ga, gb, fl = _grey_u8(a), _grey_u8(b), small.numpy()
        t_t, t_o, t_c = [], [], []
        for _ in range(args.rounds + 1):
            t0 = time.perf_counter()
            tr = T.tracks_from_flow(a, b, small, backend="torch")
            t_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            T.tracks_from_flow(a, b, small, backend="opencv")
            t_o.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            c0, c1 = _opencv(ga, gb, fl, levels, reach)
            t_c.append(time.perf_counter() - t0)
        mt, mo, mc = (statistics.median(v[1:]) * 1e3 for v in (t_t, t_o, t_c))
        # both trackers from OpenCV's corners: fmnet's LK through its internal function
        pts = torch.from_numpy(c0).float()
        gs, gt = T.grey_from_rgb(a[None]), T.grey_from_rgb(b[None])
        sp, tp = T._pyramid(gs, levels), T._pyramid(gt, levels)
        sg = [torch.cat(T._gradients(x), 1) for x in sp]
        guess = pts + T._flow_at(small, pts, H, W)
        mine, _ = T._lk(sp, tp, sg, pts, guess, 15, 10, 0.01, 1.6e-6, reach)
        d = (mine - torch.from_numpy(c1)).norm(dim=1)
        print(f"| {name} | {mt:.0f} | {mo:.0f} | {mc:.0f} | {mt / mc:.2f} | {len(tr.src)} / {len(c0)} | "
              f"{float(d.median()):.3f} / {float(d.quantile(0.9)):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
