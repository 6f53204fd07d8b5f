"""Evaluation with the DeMoN protocol: any method, any loader, per number of views.

A *method* is a callable ``method(source (3,H,W), targets (N,3,H,W), K (3,3)) -> {"R": (N,3,3), "t": (N,3),
"depth": (H,W), "failed": bool, "info": dict}`` (docs/architecture.md); ``info["flow"] (N,2,H,W)``, when present,
is scored against ground-truth flow. :func:`evaluate` runs every method on the same samples and returns::

    {method: {views: {metric: {"median": x, "mean": x, ...}, "failures": n, "failure_reasons": {cause: n},
                      "samples": n, "seconds_per_sample": x, "completeness": {...}, "intersection": {...},
                      "filled": {...}, "penalized": {...}, "bootstrap": {...}}}}

with ``views`` a string (``"2"`` = source + 1 target) and metric keys ``rot_deg``, ``trans_deg`` (one value per
source-target pair, degrees), ``l1_inv``, ``sc_inv``, ``l1_rel`` (one value per sample, after the protocol's
optimal least-squares depth scale, ``fmgeo.depth_metrics``) and ``epe`` (per pair, where ground-truth flow
exists). A failed sample (the method says ``failed``, raises, or returns non-finite values) is counted in
``failures`` and left out of these metrics; ``seconds_per_sample`` averages over all samples. The depth metrics
here are on the method's own valid pixels (finite, > 0, with ground truth).

Beside them (the fields added for fair comparisons; docs/cli.md, ``fmd eval``, describes them for users):

- every figure ``{"median", "mean"}`` also has ``median_ci`` and ``mean_ci`` (``[lo, hi]``, a percentile-bootstrap
  95% interval resampling *samples*, :func:`fmnet.stats.bootstrap_interval`, 1000 draws, seed 0; ``None`` from
  fewer than 5 samples), ``n`` (values) and ``n_samples`` (samples that gave a value);
- ``completeness``: per sample, the share of ground-truth pixels the method gives a depth for (0 for a failed
  sample);
- ``intersection``: ``l1_inv``, ``sc_inv``, ``l1_rel`` on the pixels that every method of the same
  :func:`evaluate` call covers (``methods`` names them; a sample on which any of them fails has no common pixels
  and is left out for all), ``samples`` with common pixels, and ``completeness`` (the common pixels' share of the
  ground truth, 0 where a method failed);
- ``filled``: ``l1_inv``, ``sc_inv``, ``l1_rel`` on all ground-truth pixels of all samples, each hole of a
  prediction taking the depth of the nearest pixel with one (:func:`fmnet.stats.fill_nearest`); a failed sample,
  or a map without any depth, is scored as a constant depth (after the optimal scale: the best constant);
- ``penalized``: ``rot_deg`` and ``trans_deg`` over all pairs of all samples, each pair of a failed sample (and
  any non-finite error) scored as ``penalty_deg`` = 180 deg, the largest error an answer can have, so refusing a
  hard sample never scores better than answering it;
- ``bootstrap``: ``resamples``, ``seed``, ``confidence``, ``unit`` ("sample") and ``min_samples`` of the intervals.

A method whose attribute ``uses_gt_pose`` is true (e.g. ``FMDMethod(model, gt_pose=True)``, the ``fmd-gtpose``
method of the CLI) is also given the sample's ground-truth ``T_tgt_src (N,4,4)`` as a keyword argument, like the
paper's depth table (methods given the true poses); its pose metrics are not reported (they would be zero), it
need not return ``R`` and ``t`` (a depth-only method is scored on its depth), and samples without a ground-truth
pose count as failures.

Every output is checked by :func:`check_method_output` (numpy arrays are converted; a ``(1,H,W)`` depth and a
``(N,3,1)`` translation are squeezed); what it refuses fails the sample with a reason naming the problem. Each
entry counts its failures by cause in ``failure_reasons`` (``{cause: samples}``), and :func:`evaluate` logs a
warning the first time a method fails for a cause. The method protocol, with an example of a user's own method,
is in docs/api.md ("Your own method"); :func:`load_method` imports one from ``"module:callable"`` or the
``fmd.methods`` entry-point group.

Example:
    >>> results = evaluate({"fmd": FMDMethod(fmnet.load())}, make_dataset("synthetic", None, num_views=2))
    >>> print(results_markdown(results))
"""

from __future__ import annotations

import csv
import importlib
import inspect
import io
import logging
import math
import time
from typing import Any, Callable, Iterable, Mapping

import numpy as np
import torch
from tqdm import tqdm

from fmgeo import depth_metrics, flow_epe, rotation_error_deg, translation_error_deg
from fmnet.stats import (CONFIDENCE, MIN_SAMPLES, RESAMPLES, SEED, bootstrap_interval, depth_completeness,
                         fill_nearest, intervals_overlap)

__all__ = [
    "METRICS",
    "DEPTH_METRICS",
    "POSE_METRICS",
    "PENALTY_DEG",
    "ENTRY_POINT_GROUP",
    "FMDMethod",
    "check_sample_images",
    "TrivialMethod",
    "check_method_output",
    "check_method_signature",
    "load_method",
    "method_entry_points",
    "sample_metrics",
    "coverage_metrics",
    "intersection_metrics",
    "aggregate",
    "evaluate",
    "merge_results",
    "results_from_records",
    "paired_difference",
    "results_markdown",
    "comparison_markdown",
    "results_csv",
    "overlap_statements",
]

log = logging.getLogger(__name__)

METRICS = ("rot_deg", "trans_deg", "l1_inv", "sc_inv", "l1_rel", "epe")
POSE_METRICS = ("rot_deg", "trans_deg")
DEPTH_METRICS = ("l1_inv", "sc_inv", "l1_rel")
PENALTY_DEG = 180.0  # the score of a pose a method does not give: the largest angle error there is
FILL = "nearest valid depth; a failed sample or a map without a valid pixel is a constant depth"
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


def check_sample_images(source: torch.Tensor, targets: torch.Tensor) -> None:
    """A method's image arguments: ``source (3, H, W)`` and ``targets (N, 3, H, W)`` of its size.

    Raises:
        ValueError: another shape, naming it.
    """
    if source.ndim != 3 or source.shape[0] != 3:
        raise ValueError(f"source must be (3, H, W), got {tuple(source.shape)}")
    if targets.ndim != 4 or targets.shape[1:] != source.shape:
        raise ValueError(f"targets must be (N, 3, H, W) matching source {tuple(source.shape)}, got "
                         f"{tuple(targets.shape)}")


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
        motion_prior: ``FMD.predict``'s ``motion_prior`` (None, or ``"forward"``: the ``fmd-forward`` method).
        derotate: ``FMD.predict``'s ``derotate`` (0, or the number of passes more on the targets turned back by
            the rotation so far: 2 for the ``fmd-derotate`` method).

    Example:
        >>> out = FMDMethod(fmnet.load())(source, targets, K)
        >>> out["depth"].shape  # (H, W)
    """

    def __init__(self, model: torch.nn.Module, device: str | torch.device = "cpu", gt_pose: bool = False,
                 pose_method: Method | None = None, motion_prior: str | None = None, derotate: int = 0) -> None:
        from fmnet.flow_motion import check_motion_prior

        if gt_pose and pose_method is not None:
            raise ValueError("FMDMethod: give either gt_pose=True or a pose_method, not both")
        check_motion_prior(motion_prior, "FMDMethod: motion_prior")
        if isinstance(derotate, bool) or not isinstance(derotate, int) or derotate < 0:
            raise ValueError(f"FMDMethod: derotate must be an int >= 0, got {derotate!r}")
        self.motion_prior, self.derotate = motion_prior, derotate
        self.model = getattr(model, "module", model)
        self.device = torch.device(device)
        self.uses_gt_pose = bool(gt_pose)
        self.pose_method = pose_method

    def __call__(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                 T_tgt_src: torch.Tensor | None = None) -> dict:
        check_sample_images(source, targets)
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
                                     K[None].to(self.device), **known, motion_prior=self.motion_prior,
                                     derotate=self.derotate)
        finally:
            self.model.train(was_training)
        R, t = res.R[0].float().cpu(), res.t[0].float().cpu()
        depth = res.depth[0, 0].float().cpu()
        flows = res.flows[0].float().cpu()
        failed = not (bool(torch.isfinite(R).all()) and bool(torch.isfinite(t).all()))
        return {"R": R, "t": t, "depth": depth, "failed": failed, "info": {"flow": flows, **pose_info},
                "pose_given": self.uses_gt_pose}


class TrivialMethod:
    """The baseline that knows nothing: no rotation, a forward step, a constant depth.

    ``R = I``, ``t = (0, 0, -1)`` for every target and ``depth = depth`` at every pixel. In ``X_t = R X_s + t``
    (docs/conventions.md) ``t = (0, 0, -1)`` is a target camera one unit *forward* along the source's optical
    axis (its centre ``-R^T t = (0, 0, 1)`` in the source frame); ``(0, 0, +1)`` would be a step backwards. It
    uses no image and no ground truth: the constant depth's value does not matter, since the protocol scales every
    depth map by its least-squares factor (the best constant, the score a failed sample gets in ``filled``); the
    rotation error is the true rotation's angle, the translation error the angle of the true motion to the
    optical axis. What a method scores no better than this, the metric does not separate from knowing nothing.

    Args:
        depth: the constant depth (> 0).

    Example:
        >>> out = TrivialMethod()(source, targets, K)
        >>> out["t"]  # (N, 3), every row (0, 0, -1)
    """

    uses_gt_pose = False

    def __init__(self, depth: float = 1.0) -> None:
        if not isinstance(depth, (int, float)) or not math.isfinite(depth) or depth <= 0:
            raise ValueError(f"TrivialMethod: depth must be a finite number > 0, got {depth!r}")
        self.depth = float(depth)

    def __call__(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor) -> dict:
        check_sample_images(source, targets)
        n, (H, W) = int(targets.shape[0]), source.shape[-2:]
        return {"R": torch.eye(3).repeat(n, 1, 1), "t": torch.tensor([0.0, 0.0, -1.0]).repeat(n, 1),
                "depth": torch.full((H, W), self.depth), "failed": False, "info": {}}


ENTRY_POINT_GROUP = "fmd.methods"  # importlib.metadata entry points naming methods for fmd eval / fmd compare


def method_entry_points() -> dict[str, Any]:
    """The methods other installed packages register: entry-point name -> ``importlib.metadata.EntryPoint``.

    A package declares them in its ``pyproject.toml``::

        [project.entry-points."fmd.methods"]
        my-method = "mypkg.methods:MyMethod"
    """
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def _method_from_object(obj: Any, spec: str) -> Method:
    """A class is instantiated with no arguments; any other callable is the method itself."""
    if inspect.isclass(obj):
        try:
            obj = obj()
        except Exception as exc:
            raise ValueError(f"method {spec!r}: the class {obj.__name__} is instantiated with no arguments, which "
                             f"raised {type(exc).__name__}: {exc} (give defaults to its arguments, or name a "
                             "function that builds it)") from exc
    if not callable(obj):
        raise ValueError(f"method {spec!r} is a {type(obj).__name__}, not callable as "
                         "method(source, targets, K)")
    return obj


def load_method(spec: str) -> Method:
    """A method from ``"module:callable"`` (``"pkg.mod:Class"``, ``"pkg.mod:function"``, ``"pkg.mod:obj.attr"``)
    or the name of an entry point of the :data:`ENTRY_POINT_GROUP` group.

    A class is instantiated with no arguments, a function (or any other callable) is used as it is. The module
    must be importable: installed, or its folder on ``PYTHONPATH``.

    Raises:
        ValueError: the module cannot be imported, has no such attribute, the class cannot be built without
            arguments, the object is not callable, or the name is no entry point (the message lists them).
    """
    spec = str(spec).strip()
    obj: Any
    if ":" not in spec:
        eps = method_entry_points()
        if spec not in eps:
            known = ", ".join(sorted(eps)) or "none installed"
            raise ValueError(f"method {spec!r}: not 'module:callable' and no entry point of the "
                             f"{ENTRY_POINT_GROUP!r} group (entry points: {known})")
        try:
            obj = eps[spec].load()
        except Exception as exc:
            raise ValueError(f"method {spec!r}: loading entry point {eps[spec].value!r} raised "
                             f"{type(exc).__name__}: {exc}") from exc
        return _method_from_object(obj, spec)
    module_name, _, attr = spec.partition(":")
    module_name, attr = module_name.strip(), attr.strip()
    if not module_name or not attr:
        raise ValueError(f"method {spec!r}: expected 'module:callable', e.g. 'mypkg.methods:MyMethod'")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise ValueError(f"method {spec!r}: cannot import module {module_name!r} ({exc}); it must be installed "
                         "or its folder on PYTHONPATH") from exc
    except Exception as exc:
        raise ValueError(f"method {spec!r}: importing {module_name!r} raised {type(exc).__name__}: {exc}") from exc
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"method {spec!r}: {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return _method_from_object(obj, spec)


def check_method_signature(method: Method, name: str = "method") -> None:
    """Raises a ``ValueError`` naming ``name`` when ``method`` cannot be called as ``method(source, targets, K)``
    (``method(source, targets, K, T_tgt_src=...)`` when it has a true ``uses_gt_pose``); callables whose
    signature Python cannot read are let through."""
    if not callable(method):
        raise ValueError(f"method {name!r} is a {type(method).__name__}, not callable")
    gt = bool(getattr(method, "uses_gt_pose", False))
    try:
        sig = inspect.signature(method)
    except (TypeError, ValueError):
        return
    try:
        if gt:
            sig.bind(None, None, None, T_tgt_src=None)
        else:
            sig.bind(None, None, None)
    except TypeError as exc:
        call = "method(source, targets, K, T_tgt_src=...)" if gt else "method(source, targets, K)"
        raise ValueError(f"method {name!r} cannot be called as {call}: {exc}") from None


def _as_tensor(value: Any, key: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value
    if isinstance(value, np.ndarray):
        if value.dtype == object or not (np.issubdtype(value.dtype, np.number) or value.dtype == np.bool_):
            raise ValueError(f"{key} is a numpy array of dtype {value.dtype}, not numbers")
        return torch.from_numpy(np.ascontiguousarray(value))
    raise ValueError(f"{key} is a {type(value).__name__}, expected a torch.Tensor (or numpy array)")


def _shaped(v: torch.Tensor, key: str, shape: tuple[int, ...], label: str,
            squeezable: tuple[tuple[int, ...], ...] = ()) -> torch.Tensor:
    if tuple(v.shape) == shape:
        return v
    for alt in squeezable:
        if tuple(v.shape) == alt:
            return v.reshape(shape)
    also = "".join(f" or {alt}" for alt in squeezable)
    raise ValueError(f"{key} shaped {tuple(v.shape)}, expected {label} = {shape}{also}")


def check_method_output(pred: Any, num_targets: int, size: tuple[int, int], pose_given: bool = False) -> dict:
    """Checks one output of a method against the protocol (docs/api.md, "Your own method") and returns it
    normalised for scoring.

    numpy arrays become tensors; a ``(1,H,W)`` / ``(1,1,H,W)`` depth becomes ``(H,W)``, an ``(N,3,1)`` ``t``
    becomes ``(N,3)``; ``pose_given`` is set in the returned dict when the method was given the true poses.

    Args:
        pred: what the method returned.
        num_targets: ``N``, the sample's targets.
        size: ``(H, W)`` of the source.
        pose_given: the method was handed the ground-truth poses (``uses_gt_pose``): ``R`` and ``t`` may be
            missing, and are not scored.

    Returns:
        a new dict: ``R (N,3,3)``, ``t (N,3)`` (``None`` when absent and ``pose_given``), ``depth (H,W)``,
        ``failed``, ``info`` (with ``flow (N,2,H,W)`` when given) and the other keys of ``pred``. A method that
        says ``failed`` is returned as it is (``failed`` True), unchecked.

    Raises:
        ValueError: naming the problem (not a dict, a missing or misshapen key, a type that is neither a tensor
            nor a numpy array, non-finite values).
    """
    n, (H, W) = int(num_targets), (int(size[0]), int(size[1]))
    if not isinstance(pred, Mapping):
        raise ValueError(f"returned {type(pred).__name__}, not a dict with R, t, depth, failed, info")
    out = dict(pred)
    failed = pred.get("failed", False)
    if isinstance(failed, torch.Tensor):
        failed = bool(failed.any()) if failed.numel() else False
    elif isinstance(failed, np.ndarray):
        failed = bool(failed.any())
    out["failed"] = bool(failed)
    if out["failed"]:
        return out
    info = pred.get("info")
    if info is None:
        info = {}
    if not isinstance(info, Mapping):
        raise ValueError(f"info is a {type(info).__name__}, expected a dict")
    out["info"] = dict(info)
    checks = (("R", (n, 3, 3), "(N, 3, 3)", ()), ("t", (n, 3), "(N, 3)", ((n, 3, 1),)),
              ("depth", (H, W), "(H, W)", ((1, H, W), (1, 1, H, W))))
    for key, shape, label, alt in checks:
        v = pred.get(key)
        if v is None:
            if key != "depth" and pose_given:
                out[key] = None
                continue
            need = "depth (H, W)" if key == "depth" else "R (N, 3, 3) and t (N, 3) (only a method with " \
                "uses_gt_pose = True may leave them out)"
            raise ValueError(f"{key} missing: a method must return {need}")
        v = _shaped(_as_tensor(v, key), key, shape, label, alt)
        if v.dtype == torch.bool or v.is_complex():
            raise ValueError(f"{key} has dtype {v.dtype}, expected real numbers")
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"non-finite {key}" + (" (invalid depth is 0, never NaN or inf)"
                                                    if key == "depth" else ""))
        out[key] = v
    if (out["R"] is None) != (out["t"] is None):
        raise ValueError("R and t: give both or neither")
    flow = info.get("flow")
    if flow is not None:
        out["info"]["flow"] = _shaped(_as_tensor(flow, "info['flow']"), "info['flow']", (n, 2, H, W),
                                      "(N, 2, H, W)")
    if pose_given:
        out["pose_given"] = True
    return out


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


def _gt_depth(sample: Mapping[str, Any]) -> torch.Tensor:
    return sample["depth"].reshape(sample["depth"].shape[-2:]).double()


def _scored_depth(d: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> dict[str, list[float]]:
    m = depth_metrics(d.reshape(1, 1, *d.shape[-2:]).double(), gt.reshape(1, 1, *gt.shape[-2:]),
                      mask=None if mask is None else mask.reshape(1, 1, *mask.shape[-2:]))
    return {k: _finite(m[k]) for k in DEPTH_METRICS}


def coverage_metrics(pred: Mapping[str, Any] | None, sample: Mapping[str, Any], pose: bool = True,
                     penalty_deg: float = PENALTY_DEG) -> dict[str, list[float]]:
    """The figures that count what a method leaves out: completeness, filled depth, penalised pose errors.

    Args:
        pred: method output, or ``None`` for a failed sample.
        sample: dataset item (as :func:`sample_metrics`).
        pose: score the poses (False for a method given the true poses).
        penalty_deg: the error given to each pair of a failed sample and to any non-finite error.

    Returns:
        ``"completeness"`` (one value: share of ground-truth pixels with a predicted depth, 0 when failed),
        ``"filled.<l1_inv|sc_inv|l1_rel>"`` (one value, all ground-truth pixels, holes filled with the nearest
        valid depth, a constant depth when failed or empty) and ``"penalized.<rot_deg|trans_deg>"`` (one value per
        valid pair); keys without ground truth are absent.
    """
    out: dict[str, list[float]] = {}
    if pose and bool(sample["has_pose"]) and not (pred is not None and pred.get("pose_given")):
        valid = torch.as_tensor(sample["view_valid"]).bool().reshape(-1)
        T = sample["T_tgt_src"].double()[valid]
        moving = T[:, :3, 3].norm(dim=-1) > 1e-9
        if pred is None or pred.get("R") is None or pred.get("t") is None:
            rot = torch.full((int(valid.sum()),), penalty_deg, dtype=torch.float64)
            trans = torch.full((int(moving.sum()),), penalty_deg, dtype=torch.float64)
        else:
            rot = rotation_error_deg(pred["R"].double()[valid], T[:, :3, :3])
            trans = translation_error_deg(pred["t"].double()[valid][moving], T[moving, :3, 3])
        pen = rot.new_tensor(penalty_deg)
        out["penalized.rot_deg"] = [float(x) for x in torch.where(torch.isfinite(rot), rot, pen)]
        out["penalized.trans_deg"] = [float(x) for x in torch.where(torch.isfinite(trans), trans, pen)]
    if bool(sample["has_depth"]):
        gt = _gt_depth(sample)
        if not bool((torch.isfinite(gt) & (gt > 0)).any()):
            return out
        d = None if pred is None or pred.get("depth") is None else pred["depth"].reshape(gt.shape).double()
        out["completeness"] = [depth_completeness(d, gt)]
        filled = None if d is None else fill_nearest(d)
        if filled is None:
            filled = torch.ones_like(gt)
        for k, v in _scored_depth(filled, gt).items():
            out[f"filled.{k}"] = v
    return out


def intersection_metrics(preds: Mapping[str, Mapping[str, Any] | None],
                         sample: Mapping[str, Any]) -> dict[str, dict[str, list[float]]]:
    """Depth metrics of every method on the pixels all of them cover (and the ground truth has).

    Args:
        preds: method name -> output, ``None`` for a method that failed on the sample (then no pixel is common).
        sample: dataset item.

    Returns:
        name -> ``{"intersection.completeness": [share of ground-truth pixels common to all], and, when that is
        not empty, "intersection.<l1_inv|sc_inv|l1_rel>": [value]}``; ``{}`` without depth ground truth.
    """
    if not bool(sample["has_depth"]) or not preds:
        return {}
    gt = _gt_depth(sample)
    common = torch.isfinite(gt) & (gt > 0)
    n_gt = int(common.sum())
    if n_gt == 0:
        return {}
    depths = {}
    for name, p in preds.items():
        d = None if p is None else p.get("depth")
        if d is None:
            common = torch.zeros_like(common)
            break
        d = d.reshape(gt.shape).double()
        depths[name] = d
        common &= torch.isfinite(d) & (d > 0)
    share = float(common.sum()) / n_gt
    out: dict[str, dict[str, list[float]]] = {name: {"intersection.completeness": [share]} for name in preds}
    if share > 0:
        for name, d in depths.items():
            for k, v in _scored_depth(d, gt, common).items():
                out[name][f"intersection.{k}"] = v
    return out


def _groups(values: Any) -> list[list[float]]:
    """Per-sample groups: a list of lists is kept, a flat list becomes one group per value."""
    return [list(v) if isinstance(v, (list, tuple)) else [v] for v in (values or [])]


def _stat(values: Any, resamples: int = RESAMPLES, seed: int = SEED,
          confidence: float = CONFIDENCE) -> dict[str, Any]:
    groups = [[float(x) for x in g if math.isfinite(float(x))] for g in _groups(values)]
    groups = [g for g in groups if g]
    flat = [x for g in groups for x in g]
    if not flat:
        return {"median": None, "mean": None, "median_ci": None, "mean_ci": None, "n": 0, "n_samples": 0}
    a = np.asarray(flat, dtype=np.float64)
    ci = bootstrap_interval(groups, resamples=resamples, seed=seed, confidence=confidence)
    return {"median": float(np.median(a)), "mean": float(a.mean()), "median_ci": ci["median"],
            "mean_ci": ci["mean"], "n": int(a.size), "n_samples": len(groups)}


def aggregate(values: Mapping[str, Any], failures: int, samples: int, seconds: float,
              resamples: int = RESAMPLES, seed: int = SEED, confidence: float = CONFIDENCE,
              failure_reasons: Mapping[str, int] | None = None) -> dict:
    """One result entry (see the module docstring) from the values of a method on a set of samples.

    Args:
        values: key -> values; a list of per-sample lists (``[[e1, e2], [e3]]``, resampled by sample) or a flat
            list (each value its own sample). Keys: :data:`METRICS`, ``"completeness"``,
            ``"penalized.<pose metric>"``, ``"filled.<depth metric>"``, ``"intersection.<depth metric>"``,
            ``"intersection.completeness"`` (missing keys give empty figures).
        failures, samples, seconds: failed samples, all samples, total seconds.
        resamples, seed, confidence: the bootstrap of the intervals (:func:`fmnet.stats.bootstrap_interval`).
        failure_reasons: cause -> failed samples (the entry's ``failure_reasons``, most frequent first; ``{}``
            when not given).
    """
    def stat(key: str) -> dict[str, Any]:
        return _stat(values.get(key, []), resamples, seed, confidence)

    entry: dict[str, Any] = {k: stat(k) for k in METRICS}
    entry.update(failures=int(failures), samples=int(samples),
                 seconds_per_sample=float(seconds / samples) if samples else None)
    entry["failure_reasons"] = {str(k): int(v) for k, v in sorted((failure_reasons or {}).items(),
                                                                   key=lambda kv: (-kv[1], kv[0]))}
    entry["completeness"] = stat("completeness")
    inter = {k: stat(f"intersection.{k}") for k in DEPTH_METRICS}
    entry["intersection"] = {"samples": max(v["n_samples"] for v in inter.values()),
                             "completeness": stat("intersection.completeness"), **inter}
    entry["filled"] = {"fill": FILL, **{k: stat(f"filled.{k}") for k in DEPTH_METRICS}}
    entry["penalized"] = {"penalty_deg": PENALTY_DEG, **{k: stat(f"penalized.{k}") for k in POSE_METRICS}}
    entry["bootstrap"] = {"resamples": int(resamples), "seed": int(seed), "confidence": float(confidence),
                          "unit": "sample", "min_samples": MIN_SAMPLES}
    return entry


def _reported_cause(pred: Mapping[str, Any]) -> tuple[str, str]:
    """``(cause, detail)`` of a failure the method reports: ``info["reason"]`` (a short, stable cause) when given,
    else the ``reason`` of each failed target in ``info["targets"]`` (the classic pipeline's)."""
    info = pred.get("info") if isinstance(pred.get("info"), Mapping) else {}
    detail = str(info.get("failure") or info.get("message") or "")
    reason = info.get("reason")
    if isinstance(reason, str) and reason:
        return f"reported failure: {reason}", detail or reason
    targets = info.get("targets")
    if isinstance(targets, (list, tuple)):
        causes = sorted({str(d["reason"]) for d in targets if isinstance(d, Mapping) and d.get("failed")
                         and d.get("reason")})
        if causes:
            return f"reported failure: {', '.join(causes)}", detail
    return "reported failure", detail


def _raised_cause(exc: BaseException) -> str:
    reason = getattr(exc, "reason", None)
    return f"raised {type(exc).__name__}" + (f" ({reason})" if isinstance(reason, str) and reason else "")


def evaluate(methods: Mapping[str, Method], dataset: Iterable[Mapping[str, Any]], limit: int | None = None,
             progress: bool = True, desc: str = "eval", resamples: int = RESAMPLES, seed: int = SEED,
             records: list[dict] | None = None) -> dict[str, dict[str, dict]]:
    """Runs every method on the same samples of ``dataset`` and aggregates the DeMoN metrics.

    Args:
        methods: name -> method callable. All of them together define the common pixels of the
            ``intersection`` figures.
        dataset: a dataset (``__getitem__``/``__len__``) or iterable of samples with the ``fmnet.data`` keys.
        limit: evaluate only the first ``limit`` samples.
        progress: show a tqdm bar.
        desc: bar label.
        resamples: bootstrap draws of the 95% intervals (0: no intervals).
        seed: seed of the bootstrap.
        records: if a list, one record per sample and method is appended to it: ``{"method", "views", "index"
            (position in the dataset), "sample" (its name), "failed", "reason" (with the sample's details), "cause"
            (the kind of failure that ``failure_reasons`` counts), "seconds", "values": {figure key: [values]}}``
            with the keys of :func:`aggregate`; :func:`results_from_records` turns them back into
            the results (e.g. with other bootstrap settings, or for a paired comparison of two methods).

    Returns:
        ``{method: {views: {...}}}`` (see the module docstring); ``views`` is ``str(N + 1)`` for samples with
        ``N`` targets.

    Raises:
        ValueError: ``methods`` is empty, ``limit`` < 1, or a method cannot be called with the protocol's
            arguments (:func:`check_method_signature`).
        RuntimeError: a method raised anything but a RuntimeError, ValueError, ArithmeticError (or OpenCV /
            LinAlg error), which count as failures of the sample: a bug of the method, named in the message.
    """
    if not methods:
        raise ValueError("methods: at least one method is needed")
    if limit is not None and limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    n_total = len(dataset) if hasattr(dataset, "__len__") else None
    if limit is not None and n_total is not None:
        n_total = min(n_total, limit)
    def samples() -> Iterable[Mapping[str, Any]]:
        if hasattr(dataset, "__getitem__") and n_total is not None:
            for i in range(n_total):
                yield dataset[i]
        else:
            for i, s in enumerate(dataset):
                if limit is not None and i >= limit:
                    return
                yield s

    for name, method in methods.items():
        check_method_signature(method, name)
    recs: list[dict] = []
    warned: set[tuple[str, str]] = set()
    for index, sample in enumerate(tqdm(samples(), total=n_total, desc=desc, disable=not progress, leave=False)):
        targets = sample["targets"]
        n = int(targets.shape[0])
        hw = tuple(sample["source"].shape[-2:])
        views = str(n + 1)
        preds: dict[str, Mapping[str, Any] | None] = {}
        per_method: dict[str, dict] = {}
        for name, method in methods.items():
            gt_pose = bool(getattr(method, "uses_gt_pose", False))
            sample_name = str(sample.get("name", index))
            cause: str | None = None  # the stable kind of failure, counted in failure_reasons
            reason: str | None = None  # the same with this sample's details
            start = time.perf_counter()
            try:
                if gt_pose and not bool(sample["has_pose"]):
                    pred, cause = None, "no ground-truth pose for a method that uses it"
                    reason = f"{cause} (uses_gt_pose)"
                else:
                    if gt_pose:
                        out = method(sample["source"], targets, sample["K"], T_tgt_src=sample["T_tgt_src"])
                    else:
                        out = method(sample["source"], targets, sample["K"])
                    try:
                        pred = check_method_output(out, n, hw, pose_given=gt_pose)
                    except ValueError as exc:
                        pred, cause = None, f"invalid output: {exc}"
                        reason = cause
                    else:
                        if pred["failed"]:
                            cause, reason = _reported_cause(pred)
                            reason = cause + (f" ({reason})" if reason else "")
                            pred = None
            except _METHOD_ERRORS as exc:
                pred, cause, reason = None, _raised_cause(exc), f"raised {type(exc).__name__}: {exc}"
            except Exception as exc:  # a bug of the method, not a hard sample: stop with its name, not a traceback
                raise RuntimeError(f"method {name!r} raised {type(exc).__name__} on sample {sample_name}: {exc} "
                                   "(RuntimeError, ValueError and ArithmeticError count as a failure of the "
                                   "sample; other exceptions stop the evaluation)") from exc
            rec: dict[str, Any] = {"method": name, "views": views, "index": index, "sample": sample_name,
                                   "failed": cause is not None, "reason": reason if cause is not None else None,
                                   "cause": cause, "seconds": time.perf_counter() - start, "values": {}}
            if cause is not None:
                if (name, cause) not in warned:
                    warned.add((name, cause))
                    log.warning("%s failed on sample %s: %s (counted in failure_reasons; warned once per method "
                                "and cause)", name, sample_name, reason)
                else:
                    log.debug("%s failed on %s: %s", name, sample_name, reason)
            else:
                rec["values"].update(sample_metrics(pred, sample))
            preds[name] = pred
            rec["values"].update(coverage_metrics(pred, sample, pose=not gt_pose))
            per_method[name] = rec
        for name, per in intersection_metrics(preds, sample).items():
            per_method[name]["values"].update(per)
        recs.extend(per_method.values())
    if records is not None:
        records.extend(recs)
    return results_from_records(recs, resamples=resamples, seed=seed, methods=list(methods))


def results_from_records(records: Iterable[Mapping[str, Any]], resamples: int = RESAMPLES, seed: int = SEED,
                         methods: list[str] | None = None) -> dict[str, dict[str, dict]]:
    """The results of :func:`evaluate` from its per-sample ``records`` (e.g. read back from ``samples.jsonl``).

    Args:
        records: the records (any order; grouped by method, then views).
        resamples, seed: the bootstrap of the intervals.
        methods: the methods whose common pixels the ``intersection`` figures are (default: all in the records).

    Returns:
        ``{method: {views: entry}}``, methods in order of first appearance, views sorted.
    """
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["method"], str(r["views"])), []).append(r)
    names = methods if methods is not None else list(dict.fromkeys(m for m, _ in groups))
    results: dict[str, dict[str, dict]] = {}
    for (name, views), rs in groups.items():
        values: dict[str, list] = {}
        for r in rs:
            for k, v in r["values"].items():
                values.setdefault(k, []).append(list(v))
        causes: dict[str, int] = {}
        for r in rs:
            if r["failed"]:
                cause = str(r.get("cause") or r.get("reason") or "failed")
                causes[cause] = causes.get(cause, 0) + 1
        entry = aggregate(values, sum(bool(r["failed"]) for r in rs), len(rs), sum(float(r["seconds"]) for r in rs),
                          resamples=resamples, seed=seed, failure_reasons=causes)
        entry["intersection"]["methods"] = list(names)
        results.setdefault(name, {})[views] = entry
    return {name: dict(sorted(v.items(), key=lambda kv: int(kv[0]))) for name, v in results.items()}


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


# The figures of the tables: (path in an entry, label in the side-by-side table, short column label).
_ROWS: tuple[tuple[tuple[str, ...], str, str], ...] = (
    (("rot_deg",), "rot (deg), solved samples", "rot"),
    (("penalized", "rot_deg"), "rot (deg), failures as 180 deg", "rot fail=180"),
    (("trans_deg",), "trans (deg), solved samples", "trans"),
    (("penalized", "trans_deg"), "trans (deg), failures as 180 deg", "trans fail=180"),
    (("completeness",), "depth completeness (share of GT pixels)", "complete"),
    (("l1_inv",), "L1-inv, own valid pixels", "L1-inv"),
    (("intersection", "l1_inv"), "L1-inv, common pixels", "L1-inv common"),
    (("filled", "l1_inv"), "L1-inv, all GT pixels, holes filled", "L1-inv filled"),
    (("sc_inv",), "sc-inv, own valid pixels", "sc-inv"),
    (("intersection", "sc_inv"), "sc-inv, common pixels", "sc-inv common"),
    (("filled", "sc_inv"), "sc-inv, all GT pixels, holes filled", "sc-inv filled"),
    (("l1_rel",), "L1-rel, own valid pixels", "L1-rel"),
    (("intersection", "l1_rel"), "L1-rel, common pixels", "L1-rel common"),
    (("filled", "l1_rel"), "L1-rel, all GT pixels, holes filled", "L1-rel filled"),
    (("epe",), "EPE (px)", "EPE"),
)

_CSV_BLOCKS = (("completeness", ("completeness",)),
               *((f"penalized_{k}", ("penalized", k)) for k in POSE_METRICS),
               *((f"intersection_{k}", ("intersection", k)) for k in DEPTH_METRICS),
               ("intersection_completeness", ("intersection", "completeness")),
               *((f"filled_{k}", ("filled", k)) for k in DEPTH_METRICS))


def _figure(entry: Mapping[str, Any] | None, path: tuple[str, ...]) -> Mapping[str, Any] | None:
    """The ``{"median", "mean", ...}`` figure at ``path`` of an entry (``None`` if absent, e.g. older JSON)."""
    x: Any = entry
    for key in path:
        if not isinstance(x, Mapping) or key not in x:
            return None
        x = x[key]
    return x if isinstance(x, Mapping) else None


def _ci(iv: Any) -> str:
    return f" [{_fmt(iv[0])}, {_fmt(iv[1])}]" if iv else ""


def _cell(fig: Mapping[str, Any] | None) -> str:
    """``median [lo, hi] / mean [lo, hi]`` (intervals where known)."""
    if fig is None:
        return "- / -"
    return f"{_fmt(fig['median'])}{_ci(fig.get('median_ci'))} / {_fmt(fig['mean'])}{_ci(fig.get('mean_ci'))}"


def _rows_present(results: Mapping[str, Mapping[str, dict]]) -> list[tuple[tuple[str, ...], str, str]]:
    return [r for r in _ROWS if any((_figure(e, r[0]) or {}).get("median") is not None
                                    for v in results.values() for e in v.values())]


def _views(results: Mapping[str, Mapping[str, dict]]) -> list[str]:
    return sorted({v for per in results.values() for v in per}, key=int)


def overlap_statements(results: Mapping[str, Mapping[str, dict]], views: str) -> list[str]:
    """One line per figure: which methods' 95% intervals of the median overlap, which are disjoint.

    Two methods whose intervals overlap are not shown to differ by these samples; disjoint ones are written
    ``a < b`` (lower median first). Figures with fewer than two methods with an interval are left out.

    Args:
        results: :func:`evaluate` results.
        views: the number of views (a key of the per-method dicts).
    """
    lines = []
    names = [n for n in results if views in results[n]]
    for path, label, _ in _rows_present(results):
        ivs = {n: (_figure(results[n][views], path) or {}) for n in names}
        have = [n for n in names if ivs[n].get("median_ci")]
        if len(have) < 2:
            continue
        same, apart = [], []
        for i, a in enumerate(have):
            for b in have[i + 1:]:
                if intervals_overlap(ivs[a]["median_ci"], ivs[b]["median_ci"]):
                    same.append(f"{a} ~ {b}")
                else:
                    lo, hi = (a, b) if ivs[a]["median"] < ivs[b]["median"] else (b, a)
                    apart.append(f"{lo} < {hi}")
        parts = []
        if apart:
            parts.append("disjoint: " + ", ".join(apart))
        if same:
            parts.append("overlap: " + ", ".join(same))
        lines.append(f"- {label}: " + "; ".join(parts))
    return lines


def _overlap_block(results: Mapping[str, Mapping[str, dict]], views: str) -> str:
    lines = overlap_statements(results, views)
    if not lines:
        return ""
    head = (f"95% intervals of the medians ({views} views; bootstrap over samples): where two overlap, these "
            "samples do not show a difference; `a < b`: disjoint, a lower.")
    return "\n\n" + head + "\n\n" + "\n".join(lines)


def _reasons_text(entry: Mapping[str, Any]) -> str:
    """``cause (n); cause (n)`` of an entry's ``failure_reasons`` (``-`` when none), safe in a table cell."""
    reasons = entry.get("failure_reasons") or {}
    if not reasons:
        return "-"
    return "; ".join(f"{k} ({v})" for k, v in reasons.items()).replace("|", "/").replace("\n", " ")


def _reasons_block(results: Mapping[str, Mapping[str, dict]]) -> str:
    lines = [f"- {name}, {views} views: {_reasons_text(e)}" for name, per in results.items()
             for views, e in per.items() if e.get("failure_reasons")]
    return "\n\nFailure reasons (samples):\n\n" + "\n".join(lines) if lines else ""


def _samples_note(results: Mapping[str, Mapping[str, dict]]) -> str:
    e = next((e for v in results.values() for e in v.values()), {})
    b = e.get("bootstrap") if isinstance(e, Mapping) else None
    if not b:
        return ""
    return (f"Cells: median [95% interval] / mean [95% interval]; percentile bootstrap over samples, "
            f"{b['resamples']} draws, seed {b['seed']}; no interval from fewer than "
            f"{b.get('min_samples', MIN_SAMPLES)} samples. Common pixels: those every method of the table covers "
            f"(samples where a method failed have none). Holes filled: nearest valid depth, a failed sample a "
            f"constant depth. Failures as {PENALTY_DEG:g} deg: every pair of a failed sample scores "
            f"{PENALTY_DEG:g} deg.")


def results_markdown(results: Mapping[str, Mapping[str, dict]]) -> str:
    """One row per (method, views): ``median [95%] / mean [95%]`` of every figure, failures, samples, seconds.

    Then, per number of views with two or more methods, which methods' median intervals overlap
    (:func:`overlap_statements`).
    """
    rows = _rows_present(results)
    head = ["method", "views"] + [r[2] for r in rows] + ["failures", "samples", "common samples", "s/sample"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, per_views in results.items():
        for views, e in per_views.items():
            cells = [name, views] + [_cell(_figure(e, r[0])) for r in rows]
            inter = e.get("intersection") or {}
            cells += [str(e["failures"]), str(e["samples"]), str(inter.get("samples", "-")),
                      _fmt(e["seconds_per_sample"])]
            lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    note = _samples_note(results)
    if note:
        text += "\n\n" + note
    text += _reasons_block(results)
    for views in _views(results):
        text += _overlap_block(results, views)
    return text + "\n"


def comparison_markdown(results: Mapping[str, Mapping[str, dict]]) -> str:
    """Side-by-side table per number of views: one row per figure, ``median [95%] / mean [95%]`` per method
    column, then the counts and which methods' median intervals overlap (:func:`overlap_statements`)."""
    names = list(results)
    rows = _rows_present(results)
    blocks = []
    note = _samples_note(results)
    if note:
        blocks.append(note)
    for views in _views(results):
        lines = [f"**{views} views**", "", "| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for path, label, _ in rows:
            cells = []
            for name in names:
                e = results[name].get(views)
                cells.append("n/a" if e is None else _cell(_figure(e, path)))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        counts = (("failures", lambda e: str(e["failures"])), ("failure reasons (samples)", _reasons_text),
                  ("samples", lambda e: str(e["samples"])),
                  ("samples with common pixels", lambda e: str((e.get("intersection") or {}).get("samples", "-"))),
                  ("common pixels (share of GT)", lambda e: _cell(_figure(e, ("intersection", "completeness")))),
                  ("seconds per sample", lambda e: _fmt(e["seconds_per_sample"])))
        for label, get in counts:
            cells = ["n/a" if results[n].get(views) is None else get(results[n][views]) for n in names]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        blocks.append("\n".join(lines) + _overlap_block(results, views))
    return "\n\n".join(blocks) + "\n"


def results_csv(results: Mapping[str, Mapping[str, dict]]) -> str:
    """CSV text: one row per (method, views).

    Columns: ``method, views``, ``<metric>_median`` / ``<metric>_mean`` for :data:`METRICS`, ``failures,
    samples, seconds_per_sample`` (the original columns, in their original order), then the added ones:
    ``<metric>_median_lo/_hi``, ``<metric>_mean_lo/_hi`` (95% intervals), the same four plus ``_median`` /
    ``_mean`` for ``completeness``, ``penalized_<pose metric>``, ``intersection_<depth metric>``,
    ``intersection_completeness``, ``filled_<depth metric>``, and ``intersection_samples``, ``penalty_deg``,
    ``bootstrap_resamples``, ``bootstrap_seed``, ``failure_reasons`` (``cause (n); cause (n)``, empty when
    none).
    """
    def num(x: Any) -> str:
        return "" if x is None else f"{x:.6g}"

    def bounds(fig: Mapping[str, Any] | None) -> list[str]:
        out = []
        for s in ("median", "mean"):
            iv = None if fig is None else fig.get(f"{s}_ci")
            out += ["", ""] if not iv else [num(iv[0]), num(iv[1])]
        return out

    buf = io.StringIO()
    bound_cols = ("median_lo", "median_hi", "mean_lo", "mean_hi")
    cols = ["method", "views"] + [f"{k}_{s}" for k in METRICS for s in ("median", "mean")] + \
        ["failures", "samples", "seconds_per_sample"]
    cols += [f"{k}_{b}" for k in METRICS for b in bound_cols]
    cols += [f"{name}_{s}" for name, _ in _CSV_BLOCKS for s in ("median", "mean") + bound_cols]
    cols += ["intersection_samples", "penalty_deg", "bootstrap_resamples", "bootstrap_seed", "failure_reasons"]
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for name, per_views in results.items():
        for views, e in per_views.items():
            row = [name, views] + [num(e[k][s]) for k in METRICS for s in ("median", "mean")]
            row += [e["failures"], e["samples"], num(e["seconds_per_sample"])]
            for k in METRICS:
                row += bounds(e[k])
            for _, path in _CSV_BLOCKS:
                fig = _figure(e, path)
                row += ["" if fig is None else num(fig["median"]), "" if fig is None else num(fig["mean"])]
                row += bounds(fig)
            inter, boot = e.get("intersection") or {}, e.get("bootstrap") or {}
            row += [inter.get("samples", ""), (e.get("penalized") or {}).get("penalty_deg", ""),
                    boot.get("resamples", ""), boot.get("seed", ""),
                    "; ".join(f"{k} ({v})" for k, v in (e.get("failure_reasons") or {}).items())]
            w.writerow(row)
    return buf.getvalue()


def paired_difference(records: Iterable[Mapping[str, Any]], key: str, first: tuple[str, str | int],
                      second: tuple[str, str | int], resamples: int = RESAMPLES, seed: int = SEED) -> dict[str, Any]:
    """Per-sample difference ``second - first`` of one figure, with bootstrap intervals over the paired samples.

    A paired comparison is sharper than whether two intervals overlap: the scatter between samples (easy and hard
    scenes) cancels. Records are paired by their ``index`` (position in the dataset): two methods on the same
    views are always the same sample; two view counts are the same scene where the loader keeps the index
    (``synthetic``: scene ``i`` is the same with more targets, the first target too).

    Args:
        records: per-sample records of :func:`evaluate` (``records=``, ``fmd eval --samples``, compare's
            ``samples.jsonl``).
        key: a figure key of the records, e.g. ``"l1_rel"``, ``"filled.l1_rel"``, ``"penalized.rot_deg"``; a
            sample with several values (one per target) contributes their mean.
        first, second: ``(method, views)``.
        resamples, seed: the bootstrap (:func:`fmnet.stats.bootstrap_interval`).

    Returns:
        ``{"n", "median", "mean", "median_ci", "mean_ci", "lower"}``: paired samples, the median and mean
        difference with 95% intervals (``None`` from fewer than 5 pairs), and in how many pairs ``second`` is
        lower.
    """
    def values(method: str, views: str | int) -> dict[int, float]:
        out = {}
        for r in records:
            if r["method"] == method and str(r["views"]) == str(views) and r["values"].get(key):
                v = [x for x in r["values"][key] if math.isfinite(x)]
                if v:
                    out[int(r["index"])] = float(np.mean(v))
        return out

    records = list(records)
    a, b = values(*first), values(*second)
    diffs = [b[i] - a[i] for i in sorted(set(a) & set(b))]
    if not diffs:
        return {"n": 0, "median": None, "mean": None, "median_ci": None, "mean_ci": None, "lower": 0}
    ci = bootstrap_interval([[d] for d in diffs], resamples=resamples, seed=seed)
    d = np.asarray(diffs)
    return {"n": len(diffs), "median": float(np.median(d)), "mean": float(d.mean()), "median_ci": ci["median"],
            "mean_ci": ci["mean"], "lower": int((d < 0).sum())}
