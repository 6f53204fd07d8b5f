"""The demo scenario of ``fmd demo``: a rendered scene with ground truth, the network on 2 and 4 of its views and the
classic baseline beside it, scored with DeMoN's protocol.

Needs no data: the project's scene generator (``fmnet.data``, ``format="synthetic"``) renders one scene with four
views; the network runs on its source with 1 target and with 3 targets (:func:`fmnet.pipeline.predict_views`), the
classic SIFT + 8-point + plane-sweep baseline (``baselines.classic``) and the network given the classic poses on the
same views. Errors: rotation and translation-direction angles in degrees, DeMoN's depth metrics after least-squares
scaling, flow end-point error (:func:`errors_against_truth`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from fmnet.io import write_depth_npy, write_image, write_prediction
from fmnet.io.visualize import color_from_inverse_depth, inverse_depth_range
from fmnet.pipeline.auto import AutoConfig, auto_job, sweep_fused_depth, sweep_validity
from fmnet.pipeline.predict import predict_views
from fmnet.pipeline.resources import check_output_folder
from fmnet.pipeline.validity import source_validity

__all__ = ["run_demo", "DemoResult", "errors_against_truth", "VIEWS", "DEFAULT_SEED", "DEFAULT_SIZE"]

VIEWS = (2, 4)  # views (source + targets) the network runs on
DEFAULT_SEED = 2000  # the held-out test split of docs/results.md
DEFAULT_SIZE = (320, 256)  # the evaluation size of docs/results.md


def errors_against_truth(R: torch.Tensor, t: torch.Tensor, depth: torch.Tensor, R_gt: torch.Tensor,
                         t_gt: torch.Tensor, depth_gt: torch.Tensor, valid: torch.Tensor | None = None,
                         flows: torch.Tensor | None = None, flows_gt: torch.Tensor | None = None,
                         flows_valid: torch.Tensor | None = None) -> dict[str, float]:
    """Mean rotation / translation-direction errors and flow EPE over targets, DeMoN depth metrics, of one sample.

    The same metrics as ``fmd eval`` (``fmnet.evaluate.sample_metrics``), averaged over the targets.

    Args:
        R: ``(N, 3, 3)``, ``t``: ``(N, 3)`` predicted ``T_tgt_src``; ``depth``: ``(H, W)`` or ``(1, H, W)``.
        R_gt, t_gt, depth_gt: the ground truth, same shapes.
        valid: optional ``(N,)`` bool, the targets whose pose exists (a method's failed targets are left out).
        flows, flows_gt: optional ``(N, 2, H, W)`` predicted and true flow; ``flows_valid``: ``(N, 1, H, W)``.

    Returns:
        ``rot_deg``, ``trans_deg``, ``l1_inv``, ``sc_inv``, ``l1_rel``, ``epe``; NaN where nothing is valid (no
        pose, no pixel with depth > 0, no flow).
    """
    from fmgeo import depth_metrics, flow_epe, rotation_error_deg, translation_error_deg

    keep = torch.ones(R.shape[0], dtype=torch.bool) if valid is None else valid.bool()
    nan = float("nan")
    rot = trans = nan
    if keep.any():
        rot = float(rotation_error_deg(R[keep].double(), R_gt[keep].double()).mean())
        trans = float(translation_error_deg(t[keep].double(), t_gt[keep].double()).mean())
    H, W = depth_gt.shape[-2:]
    d = depth.double().reshape(1, 1, H, W)
    out = {"rot_deg": rot, "trans_deg": trans, "l1_inv": nan, "sc_inv": nan, "l1_rel": nan, "epe": nan}
    if flows is not None and flows_gt is not None:
        epe = flow_epe(flows.double(), flows_gt.double(), flows_valid)
        epe = epe[torch.isfinite(epe)]
        out["epe"] = float(epe.mean()) if epe.numel() else nan
    if (d > 0).any():
        m = depth_metrics(d, depth_gt.double().reshape(1, 1, H, W))
        out.update(l1_inv=float(m["l1_inv"][0]), sc_inv=float(m["sc_inv"][0]), l1_rel=float(m["l1_rel"][0]))
    return out


@dataclass
class DemoResult:
    """The errors of every method on the demo scene.

    Attributes:
        rows: one dict per number of views and method (``"fmd"``: the network's own poses; ``"fmd-auto"``: the
            default pipeline, ``fmd infer --poses auto``, whose files are written; ``"classic"``;
            ``"fmd+classic-pose"``: the network given the classic poses):
            ``views``, ``method``, ``time`` (seconds), the keys of :func:`errors_against_truth`, and ``note`` (a
            classic failure).
        seed: the scene's seed; ``size``: ``(W, H)`` of its images.
        folders: views -> the folder of the ``fmd infer`` files of that run (empty without ``out``).
    """

    rows: list[dict]
    seed: int
    size: tuple[int, int]
    folders: dict[int, Path] = field(default_factory=dict)


def run_demo(model, out: str | os.PathLike | None = None, seed: int = DEFAULT_SEED,
             size: tuple[int, int] = DEFAULT_SIZE, classic: bool = True, progress: bool = False) -> DemoResult:
    """Render a scene, run ``model`` on 2 and 4 of its views and (optionally) the classic baseline, score them.

    Args:
        model: an :class:`fmnet.FMD` (its ``default_precision`` is used).
        out: a folder for ``out/views2`` and ``out/views4`` (the files of ``fmd infer``, with the ground truth in
            ``summary.png``, ``gt_depth.npy`` and, with ``classic``, ``classic_depth_color.png``); None = no files.
        seed: the base seed of the generated scene.
        size: ``(W, H)`` of the rendered images.
        classic: also run ``baselines.classic.ClassicMethod`` and the network given its poses.
        progress: show a tqdm progress bar.

    Returns:
        The :class:`DemoResult`.

    Raises:
        ValueError: an ``out`` that is not a writable folder.
    """
    from tqdm import tqdm

    from fmnet.data import make_dataset

    out_root = None if out is None else check_output_folder(out)
    size = tuple(size)
    steps = ["scene"] + [f"{who} {v} views" for v in VIEWS for who in ("fmd",) + (("classic",) if classic else ())]
    bar = tqdm(total=len(steps), desc="fmd demo", unit="step", disable=not progress)
    bar.set_postfix_str("rendering the scene")
    sample = make_dataset("synthetic", num_views=max(VIEWS), size=size, seed=seed, length=1)[0]
    bar.update()
    source, K = sample["source"], sample["K"].double()
    R_gt_all, t_gt_all = sample["T_tgt_src"][:, :3, :3], sample["T_tgt_src"][:, :3, 3]
    depth_gt = sample["depth"][0]
    method = None
    if classic:
        from baselines.classic import ClassicMethod

        method = ClassicMethod()
    rows, folders = [], {}
    for views in VIEWS:
        n = views - 1
        targets, R_gt, t_gt = sample["targets"][:n], R_gt_all[:n], t_gt_all[:n]
        bar.set_postfix_str(f"fmd, {views} views")
        t0 = time.perf_counter()
        depth, flows, T = predict_views(model, source, targets, K)
        elapsed = time.perf_counter() - t0
        err = errors_against_truth(T[:, :3, :3], T[:, :3, 3], depth, R_gt, t_gt, depth_gt, flows=flows,
                                   flows_gt=sample["flow"][:n], flows_valid=sample["flow_valid"][:n])
        rows.append(dict(views=views, method="fmd", time=elapsed, **err))
        names = [f"target{i + 1}.png" for i in range(n)]
        bar.set_postfix_str(f"fmd-auto, {views} views")
        t0 = time.perf_counter()  # the default pipeline (fmd infer --poses auto): its files are the ones written
        depth, flows, T, records = auto_job(model, source, targets, K, config=AutoConfig(depth="network"))
        from_sweep = torch.zeros_like(depth, dtype=torch.bool)
        if records[0].source != "network":  # as fmd infer --depth fused
            depth, from_sweep = sweep_fused_depth(depth, source, targets, K, T, records, return_mask=True)
        elapsed = time.perf_counter() - t0
        err = errors_against_truth(T[:, :3, :3], T[:, :3, 3], depth, R_gt, t_gt, depth_gt, flows=flows,
                                   flows_gt=sample["flow"][:n], flows_valid=sample["flow_valid"][:n])
        rows.append(dict(views=views, method="fmd-auto", time=elapsed,
                         note="poses: " + ", ".join(r.source for r in records), **err))
        valid, info, warnings = source_validity(flows, K, T, names, "source.png", source, targets)
        valid = sweep_validity(valid, from_sweep, info)
        for entry, rec in zip(info["per_target"], records):
            entry.update(rec.to_dict())
        extras = {"gt_depth.npy": lambda path: write_depth_npy(path, depth_gt)}
        bar.update()
        if method is not None:
            bar.set_postfix_str(f"classic, {views} views")
            t0 = time.perf_counter()
            res = method(source, targets, K.float())
            elapsed = time.perf_counter() - t0
            per_target = (res.get("info") or {}).get("targets") or [{}] * n
            ok = torch.tensor([not bool(p.get("failed", False)) for p in per_target], dtype=torch.bool)
            err = errors_against_truth(res["R"], res["t"], res["depth"], R_gt, t_gt, depth_gt, valid=ok)
            note = None
            if res["failed"]:
                note = f"pose failed for {int((~ok).sum())} of {n} target(s), left out"
            rows.append(dict(views=views, method="classic", time=elapsed, note=note, **err))
            if bool(ok.any()):  # the network along the classic poses' epipolar lines (fmd infer --poses classic)
                T_c = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
                T_c[:, :3, :3], T_c[:, :3, 3] = res["R"].double(), res["t"].double()
                t0 = time.perf_counter()
                depth_c, flows_c, T_out = predict_views(model, source, targets, K, T_known=T_c, known=ok)
                elapsed = time.perf_counter() - t0 + res.get("info", {}).get("time_pose_s", 0.0)
                err = errors_against_truth(T_out[:, :3, :3], T_out[:, :3, 3], depth_c, R_gt, t_gt, depth_gt,
                                           flows=flows_c, flows_gt=sample["flow"][:n],
                                           flows_valid=sample["flow_valid"][:n])
                rows.append(dict(views=views, method="fmd+classic-pose", time=elapsed, **err))
            rng = inverse_depth_range(depth_gt)
            d = res["depth"].double()
            ok = (d > 0) & (depth_gt > 0)
            ratio = float((depth_gt[ok] / d[ok]).median()) if ok.any() else 1.0
            classic_png = color_from_inverse_depth(d * ratio, rng)
            extras["classic_depth_color.png"] = lambda path, img=classic_png: write_image(path, img)
            bar.update()

        def write_extras(tmp: Path, extras=extras) -> None:
            for name, write in extras.items():
                write(tmp / name)

        if out_root is None:
            continue
        folders[views] = out_root / f"views{views}"
        write_prediction(folders[views], source, K, depth, flows, T, targets=targets, source_name="source.png",
                         target_names=names, depth_gt=depth_gt, valid=valid, extra=write_extras,
                         summary={"warnings": warnings, **info})
    bar.close()
    return DemoResult(rows, seed, size, folders)
