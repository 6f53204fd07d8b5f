"""Evaluation with the DeMoN protocol: any method, any loader, per number of views.

A *method* is a callable ``method(source (3,H,W), targets (N,3,H,W), K (3,3)) -> {"R": (N,3,3), "t": (N,3),
"depth": (H,W), "failed": bool, "info": dict}`` (docs/architecture.md); ``info["flow"] (N,2,H,W)``, when present,
is scored against ground-truth flow. :func:`evaluate` runs every method on the same samples and returns::

    {method: {views: {metric: {"median": x, "mean": x}, "failures": n, "samples": n, "seconds_per_sample": x}}}

with ``views`` a string (``"2"`` = source + 1 target) and metric keys ``rot_deg``, ``trans_deg`` (one value per
source-target pair, degrees), ``l1_inv``, ``sc_inv``, ``l1_rel`` (one value per sample, after the protocol's
optimal least-squares depth scale, ``fmgeo.depth_metrics``) and ``epe`` (per pair, where ground-truth flow
exists). A failed sample (the method says ``failed``, raises, or returns non-finite values) is counted in
``failures`` and left out of the metrics; ``seconds_per_sample`` averages over all samples.

A method whose attribute ``uses_gt_pose`` is true (e.g. ``FMDMethod(model, gt_pose=True)``, the ``fmd-gtpose``
method of the CLI) is also given the sample's ground-truth ``T_tgt_src (N,4,4)`` as a keyword argument, like the
paper's depth table (methods given the true poses); its pose metrics are not reported (they would be zero), and
samples without a ground-truth pose count as failures.

Example:
    >>> results = evaluate({"fmd": FMDMethod(fmnet.load())}, make_dataset("synthetic", None, num_views=2))
    >>> print(results_markdown(results))
"""

from __future__ import annotations

import csv
import io
import logging
import math
import time
from typing import Any, Callable, Iterable, Mapping

import numpy as np
import torch
from tqdm import tqdm

from fmgeo import depth_metrics, flow_epe, rotation_error_deg, translation_error_deg

__all__ = [
    "METRICS",
    "FMDMethod",
    "sample_metrics",
    "aggregate",
    "evaluate",
    "merge_results",
    "results_markdown",
    "comparison_markdown",
    "results_csv",
]

log = logging.getLogger(__name__)

METRICS = ("rot_deg", "trans_deg", "l1_inv", "sc_inv", "l1_rel", "epe")
_LABELS = {"rot_deg": "rot (deg)", "trans_deg": "trans (deg)", "l1_inv": "L1-inv", "sc_inv": "sc-inv",
           "l1_rel": "L1-rel", "epe": "EPE (px)"}

Method = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], dict]


def _method_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [RuntimeError, ValueError, ArithmeticError, np.linalg.LinAlgError]
    try:
        import cv2

        errors.append(cv2.error)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errors)


# What a method may raise on a hard sample (counted as a failure, not a crash): torch/pycolmap RuntimeErrors
# (incl. the baselines' ClassicFailure), ValueErrors, numerical and OpenCV errors.
_METHOD_ERRORS = _method_errors()


class FMDMethod:
    """The FMD network as an evaluation method.

    Args:
        model: an :class:`fmnet.FMD` (or a DDP-wrapped one); put in eval mode while called.
        device: where the network runs.
        gt_pose: give the network the ground-truth poses (``T_tgt_src`` keyword of the call) in place of its own,
            so only flow and depth are estimated (the paper's depth evaluation with known poses).
        pose_method: another method whose poses replace the network's (e.g. the classic pipeline without its
            depth, ``ClassicMethod(ClassicConfig(depth=False))``: the ``fmd-classic`` method of the CLI). Its
            ``R, t`` are returned and scored; when it fails, the sample fails.

    Example:
        >>> out = FMDMethod(fmnet.load())(source, targets, K)
        >>> out["depth"].shape  # (H, W)
    """

    def __init__(self, model: torch.nn.Module, device: str | torch.device = "cpu", gt_pose: bool = False,
                 pose_method: Method | None = None) -> None:
        if gt_pose and pose_method is not None:
            raise ValueError("FMDMethod: give either gt_pose=True or a pose_method, not both")
        self.model = getattr(model, "module", model)
        self.device = torch.device(device)
        self.uses_gt_pose = bool(gt_pose)
        self.pose_method = pose_method

    def __call__(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                 T_tgt_src: torch.Tensor | None = None) -> dict:
        if source.ndim != 3 or source.shape[0] != 3:
            raise ValueError(f"source must be (3, H, W), got {tuple(source.shape)}")
        if targets.ndim != 4 or targets.shape[1:] != source.shape:
            raise ValueError(f"targets must be (N, 3, H, W) matching source {tuple(source.shape)}, got "
                             f"{tuple(targets.shape)}")
        if K.shape != (3, 3):
            raise ValueError(f"K must be (3, 3), got {tuple(K.shape)}")
        if self.uses_gt_pose and (T_tgt_src is None or tuple(T_tgt_src.shape) != (targets.shape[0], 4, 4)):
            raise ValueError(f"gt_pose: T_tgt_src must be ({targets.shape[0]}, 4, 4), got "
                             f"{None if T_tgt_src is None else tuple(T_tgt_src.shape)}")
        known = {}
        pose_info: dict = {}
        if self.pose_method is not None:
            posed = self.pose_method(source, targets, K)
            pose_info = {"pose_method": posed.get("info", {})}
            if posed.get("failed"):
                return {"R": posed.get("R"), "t": posed.get("t"), "depth": None, "failed": True, "info": pose_info}
            T_tgt_src = torch.eye(4).repeat(targets.shape[0], 1, 1)
            T_tgt_src[:, :3, :3] = posed["R"].float()
            T_tgt_src[:, :3, 3] = posed["t"].float()
        if self.uses_gt_pose or self.pose_method is not None:
            known = {"T_tgt_src": T_tgt_src[None].to(self.device, torch.float32),
                     "pose_known": torch.ones(1, targets.shape[0], dtype=torch.bool, device=self.device)}
        was_training = self.model.training
        self.model.eval()
        try:
            res = self.model.predict(source[None].to(self.device), targets[None].to(self.device),
                                     K[None].to(self.device), **known)
        finally:
            self.model.train(was_training)
        R, t = res.R[0].float().cpu(), res.t[0].float().cpu()
        depth = res.depth[0, 0].float().cpu()
        flows = res.flows[0].float().cpu()
        failed = not (bool(torch.isfinite(R).all()) and bool(torch.isfinite(t).all()))
        return {"R": R, "t": t, "depth": depth, "failed": failed, "info": {"flow": flows, **pose_info},
                "pose_given": self.uses_gt_pose}


def _finite(values: torch.Tensor) -> list[float]:
    v = values.detach().double().reshape(-1)
    return [float(x) for x in v[torch.isfinite(v)]]


def sample_metrics(pred: Mapping[str, Any], sample: Mapping[str, Any]) -> dict[str, list[float]]:
    """DeMoN-protocol metric values of one prediction against one dataset sample.

    Args:
        pred: method output (``R (N,3,3)``, ``t (N,3)``, ``depth (H,W)``, optional ``info["flow"] (N,2,H,W)``;
            ``pose_given`` true when the method was handed the ground-truth poses: no pose metrics then).
        sample: dataset item (``T_tgt_src (N,4,4)``, ``depth (1,H,W)``, ``flow``, ``flow_valid``,
            ``view_valid``, ``has_*``).

    Returns:
        metric name -> list of values (pose and EPE: one per valid pair; depth: one per sample). Metrics the
        sample has no ground truth for are absent.
    """
    out: dict[str, list[float]] = {}
    valid = torch.as_tensor(sample["view_valid"]).bool().reshape(-1)
    if bool(sample["has_pose"]) and pred.get("R") is not None and not pred.get("pose_given"):
        T = sample["T_tgt_src"].double()
        R_pred, t_pred = pred["R"].double(), pred["t"].double()
        out["rot_deg"] = _finite(rotation_error_deg(R_pred[valid], T[valid, :3, :3]))
        t_gt = T[valid, :3, 3]
        moving = t_gt.norm(dim=-1) > 1e-9
        out["trans_deg"] = _finite(translation_error_deg(t_pred[valid][moving], t_gt[moving]))
    if bool(sample["has_depth"]) and pred.get("depth") is not None:
        gt = sample["depth"].reshape(1, 1, *sample["depth"].shape[-2:]).double()
        d = pred["depth"].reshape(1, 1, *pred["depth"].shape[-2:]).double()
        if d.shape != gt.shape:
            raise ValueError(f"predicted depth {tuple(d.shape[-2:])} and ground truth {tuple(gt.shape[-2:])} "
                             "differ in size")
        m = depth_metrics(d, gt)
        for k in ("l1_inv", "sc_inv", "l1_rel"):
            out[k] = _finite(m[k])
    flow = (pred.get("info") or {}).get("flow")
    if bool(sample["has_flow"]) and flow is not None:
        gt = sample["flow"][valid].double()
        out["epe"] = _finite(flow_epe(flow[valid].double(), gt, sample["flow_valid"][valid]))
    return out


def _stat(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "mean": None}
    a = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "mean": float(a.mean())}


def aggregate(values: Mapping[str, list[float]], failures: int, samples: int, seconds: float) -> dict:
    """One ``{metric: {"median", "mean"}, "failures", "samples", "seconds_per_sample"}`` entry."""
    entry: dict[str, Any] = {k: _stat(list(values.get(k, []))) for k in METRICS}
    entry.update(failures=int(failures), samples=int(samples),
                 seconds_per_sample=float(seconds / samples) if samples else None)
    return entry


def _is_failure(pred: Any, n: int, hw: tuple[int, int]) -> str | None:
    if not isinstance(pred, Mapping):
        return f"returned {type(pred).__name__}, not a dict"
    if pred.get("failed"):
        return "reported failure"
    for key, shape in (("R", (n, 3, 3)), ("t", (n, 3)), ("depth", hw)):
        v = pred.get(key)
        if not isinstance(v, torch.Tensor) or tuple(v.shape) != shape:
            return f"{key} missing or not shaped {shape}"
        if not bool(torch.isfinite(v).all()):
            return f"non-finite {key}"
    return None


def evaluate(methods: Mapping[str, Method], dataset: Iterable[Mapping[str, Any]], limit: int | None = None,
             progress: bool = True, desc: str = "eval") -> dict[str, dict[str, dict]]:
    """Runs every method on the same samples of ``dataset`` and aggregates the DeMoN metrics.

    Args:
        methods: name -> method callable.
        dataset: a dataset (``__getitem__``/``__len__``) or iterable of samples with the ``fmnet.data`` keys.
        limit: evaluate only the first ``limit`` samples.
        progress: show a tqdm bar.
        desc: bar label.

    Returns:
        ``{method: {views: {...}}}`` (see the module docstring); ``views`` is ``str(N + 1)`` for samples with
        ``N`` targets.

    Raises:
        ValueError: ``methods`` is empty or ``limit`` < 1.
    """
    if not methods:
        raise ValueError("methods: at least one method is needed")
    if limit is not None and limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    n_total = len(dataset) if hasattr(dataset, "__len__") else None
    if limit is not None and n_total is not None:
        n_total = min(n_total, limit)
    acc: dict[tuple[str, str], dict[str, Any]] = {}

    def samples() -> Iterable[Mapping[str, Any]]:
        if hasattr(dataset, "__getitem__") and n_total is not None:
            for i in range(n_total):
                yield dataset[i]
        else:
            for i, s in enumerate(dataset):
                if limit is not None and i >= limit:
                    return
                yield s

    for sample in tqdm(samples(), total=n_total, desc=desc, disable=not progress, leave=False):
        targets = sample["targets"]
        n = int(targets.shape[0])
        hw = tuple(sample["source"].shape[-2:])
        views = str(n + 1)
        for name, method in methods.items():
            a = acc.setdefault((name, views), {"values": {}, "failures": 0, "samples": 0, "seconds": 0.0})
            start = time.perf_counter()
            try:
                if getattr(method, "uses_gt_pose", False):
                    if not bool(sample["has_pose"]):
                        raise ValueError("the sample has no ground-truth pose for a method that uses it")
                    pred = method(sample["source"], targets, sample["K"], T_tgt_src=sample["T_tgt_src"])
                else:
                    pred = method(sample["source"], targets, sample["K"])
                reason = _is_failure(pred, n, hw)
            except _METHOD_ERRORS as exc:
                pred, reason = None, f"raised {type(exc).__name__}: {exc}"
            a["seconds"] += time.perf_counter() - start
            a["samples"] += 1
            if reason is not None:
                a["failures"] += 1
                log.debug("%s failed on %s: %s", name, sample.get("name", "?"), reason)
                continue
            for k, vals in sample_metrics(pred, sample).items():
                a["values"].setdefault(k, []).extend(vals)
    results: dict[str, dict[str, dict]] = {}
    for (name, views), a in acc.items():
        results.setdefault(name, {})[views] = aggregate(a["values"], a["failures"], a["samples"], a["seconds"])
    return results


def merge_results(*parts: Mapping[str, Mapping[str, dict]]) -> dict[str, dict[str, dict]]:
    """Merges results of several :func:`evaluate` calls (e.g. one per number of views), views sorted."""
    merged: dict[str, dict[str, dict]] = {}
    for part in parts:
        for name, per_views in part.items():
            merged.setdefault(name, {}).update(per_views)
    return {name: dict(sorted(v.items(), key=lambda kv: int(kv[0]))) for name, v in merged.items()}


def _fmt(x: float | None) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if x != 0 and abs(x) < 0.01:
        return f"{x:.2e}"
    return f"{x:.3f}" if abs(x) < 100 else f"{x:.1f}"


def _metrics_present(results: Mapping[str, Mapping[str, dict]]) -> list[str]:
    return [k for k in METRICS if any(e[k]["median"] is not None for v in results.values() for e in v.values())]


def results_markdown(results: Mapping[str, Mapping[str, dict]]) -> str:
    """One row per (method, views): ``median / mean`` of every metric, failures, samples, seconds per sample."""
    keys = _metrics_present(results)
    head = ["method", "views"] + [f"{_LABELS[k]} med / mean" for k in keys] + ["failures", "samples", "s/sample"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, per_views in results.items():
        for views, e in per_views.items():
            cells = [name, views] + [f"{_fmt(e[k]['median'])} / {_fmt(e[k]['mean'])}" for k in keys]
            cells += [str(e["failures"]), str(e["samples"]), _fmt(e["seconds_per_sample"])]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def comparison_markdown(results: Mapping[str, Mapping[str, dict]]) -> str:
    """Side-by-side table per number of views: one row per metric, ``median / mean`` per method column."""
    names = list(results)
    all_views = sorted({v for per in results.values() for v in per}, key=int)
    keys = _metrics_present(results)
    blocks = []
    for views in all_views:
        lines = [f"**{views} views**", "", "| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for k in keys:
            cells = []
            for name in names:
                e = results[name].get(views)
                cells.append("n/a" if e is None else f"{_fmt(e[k]['median'])} / {_fmt(e[k]['mean'])}")
            lines.append(f"| {_LABELS[k]} (median / mean) | " + " | ".join(cells) + " |")
        for field_, label in (("failures", "failures"), ("samples", "samples"),
                              ("seconds_per_sample", "seconds per sample")):
            cells = []
            for name in names:
                e = results[name].get(views)
                v = None if e is None else e[field_]
                cells.append("n/a" if e is None else (_fmt(v) if field_ == "seconds_per_sample" else str(v)))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks) + "\n"


def results_csv(results: Mapping[str, Mapping[str, dict]]) -> str:
    """CSV text: one row per (method, views) with ``<metric>_median`` / ``<metric>_mean`` columns."""
    buf = io.StringIO()
    cols = ["method", "views"] + [f"{k}_{s}" for k in METRICS for s in ("median", "mean")] + \
        ["failures", "samples", "seconds_per_sample"]
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for name, per_views in results.items():
        for views, e in per_views.items():
            row = [name, views] + ["" if e[k][s] is None else f"{e[k][s]:.6g}" for k in METRICS
                                   for s in ("median", "mean")]
            row += [e["failures"], e["samples"],
                    "" if e["seconds_per_sample"] is None else f"{e['seconds_per_sample']:.6g}"]
            w.writerow(row)
    return buf.getvalue()
